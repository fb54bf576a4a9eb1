"""Build hook for the one compiled part: the plant's sub-step loops (virtual_bus/_arm_native.cpp).

Metadata and packages are in pyproject.toml. The extension is optional: on a machine without a
C++17 compiler the build warns, skips it, and the plant runs its Python loops (same results to
rounding, ~3x slower; virtual_bus/arm_native.py). It is compiled against Pinocchio's and
Eigen's headers from the build requirements (pin, cmeel-eigen: cmeel wheels put them under
site-packages/cmeel.prefix/include) and links against no Pinocchio library.
``HIL_BUILD_NATIVE=0`` builds without it (a robot's computer runs no emulated plant: it saves
the compile's minute and ~3 GB of RAM).
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

from setuptools import Extension, setup

# What pinocchio's CMake config gives every consumer of its headers (lib/cmake/pinocchio).
PINOCCHIO_DEFINES = [
    ("BOOST_MPL_LIMIT_LIST_SIZE", "30"), ("BOOST_MPL_LIMIT_VECTOR_SIZE", "30"),
    ("BOOST_MPL_CFG_NO_PREPROCESSED_HEADERS", None), ("BOOST_FUSION_INVOKE_MAX_ARITY", "12"), ("NDEBUG", None),
]


def header_dirs() -> list[str]:
    """cmeel.prefix/include (Pinocchio, Boost) and its eigen3 folder, from the build environment."""
    for entry in sys.path:
        include = Path(entry) / "cmeel.prefix" / "include"
        if (include / "pinocchio").is_dir() and (include / "eigen3" / "Eigen").is_dir():
            return [str(include), str(include / "eigen3")]
    return []


wanted = os.environ.get("HIL_BUILD_NATIVE", "1").strip() != "0"
includes = header_dirs() if wanted else []
if wanted and not includes:
    print("hil: Pinocchio/Eigen headers not found in the build environment: building without the "
          "compiled plant loops", file=sys.stderr)
extensions = [
    Extension(
        "virtual_bus._arm_native", ["virtual_bus/_arm_native.cpp"], include_dirs=includes,
        define_macros=PINOCCHIO_DEFINES, extra_compile_args=["-std=c++17", "-O3", "-g0"], language="c++",
        optional=True,
    )
] if includes else []

setup(ext_modules=extensions)
