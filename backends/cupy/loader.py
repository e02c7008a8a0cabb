"""CUDA sources of the GPU backend: where they are, what each kernel takes, how they are compiled.

The kernels live in real ``.cu``/``.cuh`` files under ``backends/cupy/kernels/``, read with
:mod:`importlib.resources` (so they are found in an installed package too). CuPy's ``RawModule(path=...)``
takes only cubin/PTX, so the sources are passed as ``code=``, with each local ``#include "x.cuh"`` replaced by
that header's text (once per program), and compiled by NVRTC on first use, once per float type and
smoothing kernel, with the templated names given as ``name_expressions``.

:data:`SIGNATURES` states the parameter list of every kernel in the tokens of :mod:`.launch`
("T*" an array of the float type, "i*" an int32 array, "T" a float scalar, "i" an int32 scalar). CuPy checks
no kernel argument, so every launch goes through :class:`.launch.KernelSet`, which casts and checks against
this table; a CPU test (tests/test_gpu_parity.py) parses the ``.cu`` files and checks that the table matches
them.
"""

from __future__ import annotations

import re
from importlib import resources

import numpy as np

# The seven scalars of GRID_PARAMS(T) in cells.cuh: origin x, y, z (m), cell size (m), nx, ny, nz (the
# domain's grid, which the boundary's static table uses). The fluid's grid is a "T*" array of the same seven
# values in device memory (cells.cuh load_grid), written by fit_grid every step.
GRID = ("T", "T", "T", "T", "i", "i", "i")

# The boundary particles' arguments of the SPH kernels: positions (B, 3) and Psi (B,) sorted by cell, their
# cell table (C + 1,), and the flag that they exist (else the arrays are one-element placeholders).
BOUNDARY = ("T*", "T*", "i*", "i")

# sph.cu FORCE_PARAMS: the inputs of the force sum (positions, velocities, densities, pressures, the cell
# table, N, the fluid's grid, the domain's grid, R, R^2, m, mu m, gravity, the
# pressure form, the boundary, the pair list, its count per particle and the flag that it is current, the
# table's drift and how many steps ago it was built: cells.cuh table_drift).
FORCE_INPUTS = ("T*", "T*", "T*", "T*", "i*", "i", "T*", *GRID, "T", "T", "T", "T", "T", "T", "T", "i",
                *BOUNDARY, "i*", "i*", "i", "i*", "i")

# sph.cu TERRAIN_PARAMS (height and normal maps, their size, origin and spacing along the two horizontal axes,
# the three axes, -e and 1 - f) and WALL_PARAMS (the domain box and -e of its walls).
TERRAIN = ("T*", "T*", "i", "i", "T", "T", "T", "T", "i", "i", "i", "T", "T")
WALLS = ("T", "T", "T", "T", "T", "T", "T")

# Kernel name -> (source file, template parameters, parameter tokens).
SIGNATURES: dict[str, tuple[str, tuple[str, ...], tuple[str, ...]]] = {
    "clear_table": ("neighbours.cu", (), ("i*", "i", "i*", "i*")),
    "hash_count": ("neighbours.cu", ("T",), ("T*", "i", "T*", "i*")),
    "scatter_to_cells": ("neighbours.cu", ("T",), ("T*", "i", "T*", "i*", "i*")),
    "reorder_by_cell": ("neighbours.cu", ("T",), ("i*", "i*", "i", "T*", "T*", "T*", "i*", "T*", "T*", "i*")),
    "neighbour_list": ("neighbours.cu", ("T",), ("T*", "i*", "i", "T*", "T", "i", "i*", "i*", "i*", "i", "T")),
    "bounding_box": ("neighbours.cu", ("T",), ("T*", "i", "i*")),
    "clear_bounds": ("neighbours.cu", (), ("i*",)),
    "fit_grid": ("neighbours.cu", ("T",), ("i*", "T", "T", "T", "T", "T", "T", "T", "i", "T*", "i*")),
    "scan_tile_sums": ("scan.cu", (), ("i*", "i", "i*", "i*")),
    "scan_tile_offsets": ("scan.cu", (), ("i*", "i", "i*")),
    "scan_tiles": ("scan.cu", (), ("i*", "i", "i*", "i*", "i*")),
    "density_pressure": ("sph.cu", ("T", "K"),
                         ("T*", "i*", "i", "T*", *GRID, "T", "T", "T", "T", "T", "i", *BOUNDARY, "T*", "T*",
                          "i*", "i*", "i*", "i")),
    "forces": ("sph.cu", ("T", "K"), (*FORCE_INPUTS, "T*")),
    "forces_move": ("sph.cu", ("T", "K"), (*FORCE_INPUTS, "T*", "T", "i", *TERRAIN, *WALLS, "T*", "T*", "i")),
    "integrate": ("sph.cu", ("T",), ("T*", "T*", "T*", "i", "T")),
    "collide_box": ("sph.cu", ("T",), ("T*", "T*", "i", *WALLS)),
    "collide_terrain": ("sph.cu", ("T",), ("T*", "T*", "i", *TERRAIN)),
}

SOURCES = ("neighbours.cu", "sph.cu", "scan.cu")

# Template argument K of the SPH kernels (smoothing.cuh SPH_CUBIC_SPLINE, ...), by sph.kernels name.
KERNEL_IDS = {"cubic_spline": 0, "gaussian": 1, "muller": 2}

# Threads per block of the scan kernels and entries per tile (scan.cu SCAN_THREADS, SCAN_TILE).
SCAN_THREADS = 512
SCAN_TILE = 512 * 4

CTYPES = {np.dtype(np.float32): "float", np.dtype(np.float64): "double"}

_INCLUDE = re.compile(r'^\s*#include\s+"([^"]+)"\s*$', re.MULTILINE)


def read_source(name: str) -> str:
    """The text of one file of ``backends/cupy/kernels``."""
    return resources.files("backends.cupy").joinpath("kernels", name).read_text(encoding="utf-8")


def defines_text(defines: dict | None) -> str:
    """``#define NAME VALUE`` lines for the compile-time choices (device_math.cuh lists them)."""
    return "".join(f"#define {name} {int(value)}\n" for name, value in sorted((defines or {}).items()))


def program_text(sources=SOURCES, defines: dict | None = None) -> str:
    """The sources concatenated, with each local include replaced by its text the first time it appears,
    after the ``defines``."""
    included: set[str] = set()

    def expand(text: str) -> str:
        def replace(match: re.Match) -> str:
            name = match.group(1)
            if name in included:
                return ""
            included.add(name)
            return expand(read_source(name))

        return _INCLUDE.sub(replace, text.replace("#pragma once", ""))

    return defines_text(defines) + "\n".join(f"// ---- {name}\n" + expand(read_source(name)) for name in sources)


def name_expression(kernel: str, dtype, kernel_id: int) -> str:
    """The C++ name of one instantiation, e.g. ``density_pressure<float, 0>``."""
    _, template, _ = SIGNATURES[kernel]
    arguments = [CTYPES[np.dtype(dtype)] if t == "T" else str(kernel_id) for t in template]
    return f"{kernel}<{', '.join(arguments)}>" if arguments else kernel


def all_name_expressions(dtype, kernel_id: int, kernels=None) -> list[str]:
    return [name_expression(k, dtype, kernel_id) for k in (kernels or SIGNATURES)]
