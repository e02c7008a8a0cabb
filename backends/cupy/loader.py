"""CUDA sources of the GPU backend: where they are, what each kernel takes, how they are compiled.

The kernels live in real ``.cu``/``.cuh`` files under ``backends/cupy/kernels/``, read with
:mod:`importlib.resources` (so they are found in an installed package too). CuPy's ``RawModule(path=...)``
takes only cubin/PTX, so the sources are passed as ``code=``, with each local ``#include "x.cuh"`` replaced by
that header's text (once per program), and compiled by NVRTC on first use, once per float type and
smoothing kernel, with the templated names given as ``name_expressions``.

:data:`SIGNATURES` states the parameter list of every kernel in the tokens of :mod:`.launch`
("T*" an array of the float type, "i*" an int32 array, "d*" a float64 array, "T" a float scalar, "i" an int32 scalar, "P" the
step's scalars as one ``StepParams<T>`` struct passed by value). CuPy checks no kernel argument, so every
launch goes through :class:`.launch.KernelSet`, which casts and checks against this table; a CPU test
(tests/test_gpu_parity.py) parses the ``.cu`` files and checks that the table matches them.

:func:`step_params_dtype` is the one host-side description of ``StepParams`` (sph.cu): it is parsed from the
struct's definition into a NumPy structured type laid out by C's rules (``align=True``), and
:func:`layout_checks` adds ``static_assert`` checks on its size, alignment and every field's offset to the
compiled program, so NVRTC and the emulation's g++ both refuse a program whose layout differs from the
host's.
"""

from __future__ import annotations

import functools
import re
from importlib import resources

import numpy as np

# sph.cu FORCE_PARAMS: the arrays of the force sum (positions, velocities, densities, pressures, the cell
# table, the fluid's grid, the boundary particles' positions, Psi and cell table, their density and pressure
# (dynamic boundaries), the pair list, its count per particle, the table's drift: cells.cuh table_drift).
FORCE_ARRAYS = ("T*", "T*", "T*", "T*", "i*", "T*", "T*", "T*", "i*", "T*", "T*", "i*", "i*", "i*")

# Kernel name -> (source file, template parameters, parameter tokens).
SIGNATURES: dict[str, tuple[str, tuple[str, ...], tuple[str, ...]]] = {
    "clear_table": ("neighbours.cu", (), ("i*", "i", "i*", "i*")),
    "hash_count": ("neighbours.cu", ("T",), ("T*", "i", "T*", "i*")),
    "scatter_to_cells": ("neighbours.cu", ("T",), ("T*", "i", "T*", "i*", "i*")),
    "reorder_by_cell": ("neighbours.cu", ("T",), ("i*", "i*", "i", "T*", "T*", "T*", "i*", "T*", "T*", "i*", "i")),
    "neighbour_list": ("neighbours.cu", ("T",), ("T*", "i*", "i", "T*", "T", "i", "i*", "i*", "i*", "i", "T")),
    "bounding_box": ("neighbours.cu", ("T",), ("T*", "i", "i*")),
    "clear_bounds": ("neighbours.cu", (), ("i*",)),
    "fit_grid": ("neighbours.cu", ("T",), ("i*", "T", "T", "T", "T", "T", "T", "T", "i", "T*", "i*")),
    "scan_tile_sums": ("scan.cu", (), ("i*", "i", "i*", "i*")),
    "scan_tile_offsets": ("scan.cu", (), ("i*", "i", "i*")),
    "scan_tiles": ("scan.cu", (), ("i*", "i", "i*", "i*", "i*")),
    "density_pressure": ("sph.cu", ("T", "K"), ("T*", "i*", "T*", "T*", "T*", "i*", "T*", "T*", "i*", "i*", "i*",
                                                "P")),
    "forces": ("sph.cu", ("T", "K"), (*FORCE_ARRAYS, "T*", "T*", "i*", "P")),
    "forces_move": ("sph.cu", ("T", "K"), (*FORCE_ARRAYS, "T*", "T*", "T*", "T*", "T*", "T*", "P")),
    "carry_moved": ("sph.cu", ("T",), ("T*", "i*", "i", "i", "T*")),
    "point_sums": ("sph.cu", ("T", "K"), ("T*", "T*", "T*", "i*", "T*", "i*", "d*", "i", "d*", "P")),
    "copy_values": ("sph.cu", ("T",), ("T*", "i", "T*")),
    "boundary_pressure": ("sph.cu", ("T",), ("T*", "T*", "P")),
    "choose_step": ("sph.cu", ("T",), ("i*", "d*", "P")),
    "boundary_update": ("sph.cu", ("T", "K"), ("T*", "T*", "T*", "i*", "T*", "i*", "T*", "T*", "d*", "P")),
    "advance_particles": ("sph.cu", ("T",), ("T*", "T*", "T*", "T*", "T*", "T*", "T*", "T*", "T*", "i*", "d*",
                                               "P")),
    "integrate": ("sph.cu", ("T",), ("T*", "T*", "T*", "P")),
    "collide_box": ("sph.cu", ("T",), ("T*", "T*", "P")),
    "collide_terrain": ("sph.cu", ("T",), ("T*", "T*", "T*", "T*", "P")),
}

SOURCES = ("neighbours.cu", "sph.cu", "scan.cu")

# Template argument K of the SPH kernels (smoothing.cuh SPH_CUBIC_SPLINE, ...), by sph.kernels name.
KERNEL_IDS = {"cubic_spline": 0, "gaussian": 1, "muller": 2, "wendland": 3}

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

    text = "\n".join(f"// ---- {name}\n" + expand(read_source(name)) for name in sources)
    return defines_text(defines) + text + (layout_checks() if "sph.cu" in sources else "")


def name_expression(kernel: str, dtype, kernel_id: int) -> str:
    """The C++ name of one instantiation, e.g. ``density_pressure<float, 0>``."""
    _, template, _ = SIGNATURES[kernel]
    arguments = [CTYPES[np.dtype(dtype)] if t == "T" else str(kernel_id) for t in template]
    return f"{kernel}<{', '.join(arguments)}>" if arguments else kernel


def all_name_expressions(dtype, kernel_id: int, kernels=None) -> list[str]:
    return [name_expression(k, dtype, kernel_id) for k in (kernels or SIGNATURES)]


# --- StepParams: the step's scalars, one struct ---------------------------------------------------------------

STEP_PARAMS = "StepParams"
_FIELD_TYPES = {"int": lambda dtype: np.dtype(np.int32), "T": np.dtype}


def _struct_fields(name: str) -> list[tuple[str, str, int]]:
    """(C type, field name, element count or 0 for a scalar) of ``template <typename T> struct name`` in
    sph.cu or cells.cuh, in order; comments are ignored."""
    for source in ("sph.cu", "cells.cuh"):
        match = re.search(r"template <typename T>\s*struct " + name + r"\s*\{(.*?)\};", read_source(source), re.DOTALL)
        if match:
            break
    else:
        raise KeyError(f"struct {name} not found in the kernel sources")
    fields = []
    for declaration in re.sub(r"//[^\n]*", "", match.group(1)).split(";"):
        declaration = declaration.strip()
        if not declaration:
            continue
        ctype, names = re.match(r"([\w<>]+)\s+(.*)", declaration, re.DOTALL).groups()
        for field in names.split(","):
            field_name, count = re.fullmatch(r"\s*(\w+)\s*(?:\[(\d+)\])?\s*", field).groups()
            fields.append((ctype, field_name, int(count or 0)))
    return fields


def _struct_dtype(name: str, dtype) -> np.dtype:
    names, formats = [], []
    for ctype, field, count in _struct_fields(name):
        if ctype in _FIELD_TYPES:
            base = _FIELD_TYPES[ctype](dtype)
        else:
            base = _struct_dtype(re.fullmatch(r"(\w+)<T>", ctype).group(1), dtype)  # a nested struct
        names.append(field)
        formats.append((base, (count,)) if count else base)
    return np.dtype({"names": names, "formats": formats}, align=True)


@functools.cache
def step_params_dtype(dtype) -> np.dtype:
    """The NumPy structured type of ``StepParams<T>`` for float type ``dtype``, laid out as C lays out the
    struct (``align=True``: each field at a multiple of its alignment, the size a multiple of the largest)."""
    return _struct_dtype(STEP_PARAMS, np.dtype(dtype))


def layout_checks() -> str:
    """``static_assert`` checks that ``StepParams<float>`` and ``StepParams<double>`` have the size, alignment and
    field offsets of :func:`step_params_dtype`: the compiler refuses a host and device layout that differ."""
    lines = ["\n// ---- StepParams layout as the host packs it (loader.layout_checks)\n"]
    for dtype, ctype in CTYPES.items():
        layout = step_params_dtype(dtype)
        struct = f"{STEP_PARAMS}<{ctype}>"
        lines.append(f'static_assert(sizeof({struct}) == {layout.itemsize}, "{struct} size");\n')
        lines.append(f'static_assert(alignof({struct}) == {layout.alignment}, "{struct} alignment");\n')
        for field in layout.names:
            offset = layout.fields[field][1]
            lines.append(f'static_assert(SPH_OFFSETOF({struct}, {field}) == {offset}, "{struct}::{field}");\n')
    return "".join(lines)
