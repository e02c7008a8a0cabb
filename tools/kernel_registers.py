"""Registers and spills of the GPU backend's kernels, from NVRTC and ptxas, without a GPU.

Compiles the CUDA program as the backend would for each configuration given (CupyBackend options as
NAME=VALUE, comma-separated; one configuration per argument; none: the defaults) for a real architecture
(sm_90, Hopper) with ptxas's verbose report, and prints each kernel's registers per thread, stack frame
and spills. Needs the nvidia-cuda-nvrtc wheel (a test dependency on x86-64 Linux). The device's own CUDA
may allocate a few registers differently; the occupancy a count allows is what matters:
65 536 registers per SM / (registers x threads per block) blocks.

    python tools/kernel_registers.py "" "pair_list=0" "density_blocks=6" [--kernels density_pressure,forces,forces_move]
"""

from __future__ import annotations

import argparse
import ctypes
import re
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from backends.cupy import loader  # noqa: E402

ENTRY = re.compile(r"Compiling entry function '_Z\d+(\w+?)I")
USED = re.compile(r"Used (\d+) registers")
FRAME = re.compile(r"(\d+) bytes stack frame, (\d+) bytes spill stores, (\d+) bytes spill loads")


def nvrtc():
    import nvidia.cuda_nvrtc as package

    for folder in package.__path__:
        for path in sorted((Path(folder) / "lib").glob("libnvrtc.so*")):
            return ctypes.CDLL(str(path))
    raise SystemExit("no libnvrtc in the nvidia-cuda-nvrtc wheel")


def parse_options(text: str) -> dict:
    from sph.commands.bench import _options

    return _options([item for item in text.split(",") if item])


def report(library, options: dict, dtype=np.float32, kernel_id: int = 0) -> dict[str, tuple[int, int, int]]:
    """kernel name -> (registers, stack frame bytes, spill store bytes)."""
    from backends.cupy import CupyBackend

    class NoDevice:
        xp = np

    defines = CupyBackend(np.dtype(dtype).name, device=NoDevice(), **options).compile_defines()
    program = ctypes.c_void_p()
    library.nvrtcCreateProgram(ctypes.byref(program), loader.program_text(defines=defines).encode(), b"p.cu", 0,
                               None, None)
    for expression in loader.all_name_expressions(dtype, kernel_id):
        library.nvrtcAddNameExpression(program, expression.encode())
    flags = [b"--gpu-architecture=sm_90", b"--ptxas-options=-v"]
    result = library.nvrtcCompileProgram(program, len(flags), (ctypes.c_char_p * len(flags))(*flags))
    size = ctypes.c_size_t()
    library.nvrtcGetProgramLogSize(program, ctypes.byref(size))
    log = ctypes.create_string_buffer(max(size.value, 1))
    library.nvrtcGetProgramLog(program, log)
    library.nvrtcDestroyProgram(ctypes.byref(program))
    if result != 0:
        raise SystemExit(f"NVRTC refused the program for {options}:\n{log.value.decode()[:3000]}")
    kernels: dict[str, tuple[int, int, int]] = {}
    name, frame = None, (0, 0, 0)
    for line in log.value.decode().splitlines():
        if (match := ENTRY.search(line)):
            name = match.group(1)
        elif (match := FRAME.search(line)):
            frame = tuple(int(g) for g in match.groups())
        elif (match := USED.search(line)) and name:
            kernels[name] = (int(match.group(1)), frame[0], frame[1])
            name = None
    return kernels


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("configurations", nargs="*", default=[""])
    parser.add_argument("--kernels", default="density_pressure,forces,forces_move")
    args = parser.parse_args(argv)
    library = nvrtc()
    wanted = [k for k in args.kernels.split(",") if k]
    for text in args.configurations or [""]:
        kernels = report(library, parse_options(text))
        cells = [f"{k} {kernels[k][0]} registers" + (f" ({kernels[k][2]} B spilled)" if kernels[k][2] else "")
                 for k in wanted if k in kernels]
        print(f"{text or 'defaults'}: " + ", ".join(cells))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
