"""CiA 402 cyclic synchronous torque: pure codecs and state machine, and the host drive.

`Cia402Bus` (drive.py, which imports canopen) is loaded lazily so that the emulated drive in
virtual_bus can import the codecs and `Cia402Joint` without the host side.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Any

from drivers.cia402.objects import DEFAULT_EDS_PATH, Cia402Joint
from drivers.cia402.statemachine import Controlword, State402, decode_state, next_controlword

if TYPE_CHECKING:
    from drivers.cia402.drive import Cia402Bus

__all__ = [
    "DEFAULT_EDS_PATH",
    "Cia402Bus",
    "Cia402Joint",
    "Controlword",
    "State402",
    "decode_state",
    "next_controlword",
]


def __getattr__(name: str) -> Any:
    if name == "Cia402Bus":
        from drivers.cia402.drive import Cia402Bus

        return Cia402Bus
    raise AttributeError(f"module 'drivers.cia402' has no attribute {name!r}")
