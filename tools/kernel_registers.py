"""Registers and spills of the GPU backend's kernels, from NVRTC and ptxas, without a GPU.

Compiles the CUDA program as the backend would for each configuration given (CupyBackend options as
NAME=VALUE, comma-separated; one configuration per argument; none: the defaults) for a real architecture
(sm_90, Hopper) with ptxas's verbose report, and prints each kernel's registers per thread, stack frame
and spills. Needs the nvidia-cuda-nvrtc wheel (a test dependency on x86-64 Linux). The device's own CUDA
may allocate a few registers differently; the occupancy a count allows is what matters:
65 536 registers per SM / (registers x threads per block) blocks.

    python tools/kernel_registers.py "" "pair_list=0" "fast_math=0" [--kernels density_pressure,forces,forces_move]

With --sass it also disassembles the sm_90 binary (cuobjdump and nvdisasm: on the PATH, or from the
nvidia-cuda-cuobjdump and nvidia-cuda-nvdisasm wheels, `pip install nvidia-cuda-cuobjdump nvidia-cuda-nvdisasm`)
and prints each kernel's static instruction count: the length of its machine code, not the instructions a
particle executes, but a change that removes instructions from the inner loops shows there.
"""

from __future__ import annotations

import argparse
import ctypes
import os
import re
import shutil
import subprocess
import sys
import tempfile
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


def report(library, options: dict, dtype=np.float32, kernel_id: int = 0,
           defines: dict | None = None) -> dict[str, tuple[int, int, int]]:
    """kernel name -> (registers, stack frame bytes, spill store bytes)."""
    return compile_report(library, options, dtype, kernel_id, defines)[0]


def compile_report(library, options: dict, dtype=np.float32, kernel_id: int = 0, defines: dict | None = None):
    """(report's table, the sm_90 binary) for one configuration: the backend's options, with ``defines``
    (CUDA macros, e.g. SPH_LAUNCH_BOUNDS=0) overriding what the options compile with."""
    from backends.cupy import CupyBackend

    class NoDevice:
        xp = np

    defines = {**CupyBackend(np.dtype(dtype).name, device=NoDevice(), **options).compile_defines(), **(defines or {})}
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
    binary = b""
    if result == 0:
        library.nvrtcGetCUBINSize(program, ctypes.byref(size))
        cubin = ctypes.create_string_buffer(size.value)
        library.nvrtcGetCUBIN(program, cubin)
        binary = cubin.raw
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
    return kernels, binary


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("configurations", nargs="*", default=[""])
    parser.add_argument("--kernels", default="density_pressure,forces,forces_move")
    parser.add_argument("--sass", action="store_true", help="also the static SASS instruction count per kernel")
    args = parser.parse_args(argv)
    library = nvrtc()
    wanted = [k for k in args.kernels.split(",") if k]
    for text in args.configurations or [""]:
        kernels, binary = compile_report(library, parse_options(text))
        lengths = sass_lengths(binary) if args.sass else {}
        cells = [f"{k} {kernels[k][0]} registers" + (f" ({kernels[k][2]} B spilled)" if kernels[k][2] else "")
                 + (f", {lengths[k]} instructions" if k in lengths else "") for k in wanted if k in kernels]
        print(f"{text or 'defaults'}: " + ", ".join(cells))
    return 0


def _nvidia_tool(name: str) -> str | None:
    """A CUDA binary tool on the PATH, or in one of the nvidia-* wheels (nvidia/cu*/bin)."""
    found = shutil.which(name)
    if found:
        return found
    try:
        import nvidia
    except ImportError:
        return None
    for folder in nvidia.__path__:
        for path in sorted(Path(folder).glob(f"*/bin/{name}")):
            return str(path)
    return None


def sass_lengths(cubin: bytes) -> dict[str, int]:
    """kernel name -> static SASS instructions, from cuobjdump -sass of the sm_90 binary."""
    cuobjdump, nvdisasm = _nvidia_tool("cuobjdump"), _nvidia_tool("nvdisasm")
    if cuobjdump is None or nvdisasm is None:
        raise SystemExit("--sass needs cuobjdump and nvdisasm: pip install nvidia-cuda-cuobjdump nvidia-cuda-nvdisasm")
    for tool in (cuobjdump, nvdisasm):
        if not os.access(tool, os.X_OK):
            raise SystemExit(f"{tool} is not executable (chmod +x it)")
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "program.cubin"
        path.write_bytes(cubin)
        environment = {**os.environ, "PATH": f"{Path(nvdisasm).parent}{os.pathsep}{os.environ.get('PATH', '')}"}
        text = subprocess.run([cuobjdump, "-sass", str(path)], capture_output=True, text=True, check=True,
                              env=environment).stdout
    lengths = {}
    for block in re.split(r"\n\s+Function : ", text)[1:]:
        length = re.match(r"_Z(\d+)", block)  # Itanium mangling: the name's length, then the name
        kernel = block[length.end():length.end() + int(length.group(1))]
        lengths[kernel] = len(re.findall(r"/\*[0-9a-f]{4,}\*/\s+[^;]+;", block))
    return lengths


if __name__ == "__main__":
    raise SystemExit(main())
