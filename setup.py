"""Build hook for the compiled parts of the plant: its sub-step loops (virtual_bus/_arm_native.cpp)
and the emulated MIT motors' per-frame work (virtual_bus/_mit_native.cpp).

Metadata and packages are in pyproject.toml. Both extensions are optional: on a machine without a
C++17 compiler the build warns, skips it, and the plant runs its Python loops (same results to
rounding, ~3x slower; virtual_bus/arm_native.py; the MIT motors: the same bytes, in Python). The
first is compiled against Pinocchio's and
Eigen's headers from the build requirements (pin, cmeel-eigen: cmeel wheels put them under
site-packages/cmeel.prefix/include) and links against no Pinocchio library.
``HIL_BUILD_NATIVE=0`` builds without them (a robot's computer runs no emulated plant: it saves
the compile's minute and ~3 GB of RAM).
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext


class FreshBuildExt(build_ext):
    """Removes an extension's old binary from the source tree before an editable (or in-place)
    build makes it again: a failed optional build would otherwise leave the last good binary
    there, and the plant would run code that no longer matches its source without a word.
    Without it the plant runs its Python loops, and says so (`hil demo`'s plant line)."""

    def build_extension(self, ext: Extension) -> None:
        if getattr(self, "editable_mode", False) or self.inplace:
            (Path(__file__).resolve().parent / self.get_ext_filename(ext.name)).unlink(missing_ok=True)
        super().build_extension(ext)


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
        depends=["virtual_bus/_plant_server.hpp", "virtual_bus/_mit_server.hpp", "virtual_bus/_cia402_server.hpp",
                 "virtual_bus/_cia402_layout.hpp", "virtual_bus/_mit_motors.hpp", "virtual_bus/_py_buffer.hpp"],
        define_macros=PINOCCHIO_DEFINES, extra_compile_args=["-std=c++17", "-O3", "-g0"], language="c++",
        optional=True,
    )
] if includes else []
if wanted:  # the emulated MIT motors' per-frame work: no headers but Python's, a second to build
    extensions.append(Extension(
        "virtual_bus._mit_native", ["virtual_bus/_mit_native.cpp"],
        depends=["virtual_bus/_mit_motors.hpp", "virtual_bus/_py_buffer.hpp"],
        extra_compile_args=["-std=c++17", "-O2", "-g0"], language="c++", optional=True,
    ))

setup(ext_modules=extensions, cmdclass={"build_ext": FreshBuildExt})
