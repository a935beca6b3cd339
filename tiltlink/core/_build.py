"""cffi (API mode) build of tiltlink.core._kernel from its C files; run by setup.py's cffi_modules."""

import os
from pathlib import Path

from cffi import FFI

_HERE = Path(__file__).resolve().parent


def _cdef() -> str:
    """kernel.h without its preprocessor lines: the declarations cffi reads."""
    lines = (_HERE / "kernel.h").read_text(encoding="utf-8").splitlines()
    return "\n".join(line for line in lines if not line.lstrip().startswith("#"))


ffibuilder = FFI()
ffibuilder.cdef(_cdef())
ffibuilder.set_source(
    "tiltlink.core._kernel",
    '#include "kernel.h"',
    sources=[
        os.path.relpath(_HERE / name)
        for name in (
            "tilt.c",
            "filters.c",
            "fusion.c",
            "pipeline.c",
            "decimal_text.c",
            "binary_frames.c",
            "clock_map.c",
            "bridge_read.c",
            "float_text.c",
        )
    ],
    include_dirs=[str(_HERE)],
    extra_compile_args=["-O3", "-ffp-contract=off", "-fno-math-errno", "-std=c99"],  # no errno: sqrt inline
    libraries=["m"],
)

if __name__ == "__main__":
    ffibuilder.compile(verbose=True)
