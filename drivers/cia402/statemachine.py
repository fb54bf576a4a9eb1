"""CiA 402 power state machine (FSA) as data tables plus pure functions, both sides.

Host side: `decode_state(statusword)` and `next_controlword(state, target, previous)` —
the transition tables of canopen's profiles/p402.py, copied as enum-keyed data (canopen's
own setter blocks and matches states by substring). Device side: `device_transition`
(what a drive does on a controlword) and `statusword_for` (what it reports).
"""
from __future__ import annotations

import enum

from drivers.cia402.errors import TransitionError
from drivers.errors import ProtocolDecodeError


class State402(enum.IntEnum):
    NOT_READY_TO_SWITCH_ON = 0
    SWITCH_ON_DISABLED = 1
    READY_TO_SWITCH_ON = 2
    SWITCHED_ON = 3
    OPERATION_ENABLED = 4
    QUICK_STOP_ACTIVE = 5
    FAULT_REACTION_ACTIVE = 6
    FAULT = 7

    @property
    def label(self) -> str:
        """The CiA 402 name, e.g. 'OPERATION ENABLED' (canopen's spelling)."""
        return self.name.replace("_", " ")


class Controlword(enum.IntEnum):
    """Controlword 0x6040 commands (bits 0 SO, 1 EV, 2 QS active low, 3 EO, 7 fault reset)."""

    DISABLE_VOLTAGE = 0x00
    QUICK_STOP = 0x02
    SHUTDOWN = 0x06
    SWITCH_ON = 0x07  # also "disable operation" from OPERATION ENABLED
    ENABLE_OPERATION = 0x0F
    FAULT_RESET = 0x80  # acts on the rising edge of bit 7


FAULT_RESET_BIT = 0x80

#: Statusword 0x6041 (mask, value) per state — canopen p402 SW_MASK, FIELD_NOTES §1a.
STATUSWORD_TABLE: dict[State402, tuple[int, int]] = {
    State402.NOT_READY_TO_SWITCH_ON: (0x4F, 0x00),
    State402.SWITCH_ON_DISABLED: (0x4F, 0x40),
    State402.READY_TO_SWITCH_ON: (0x6F, 0x21),
    State402.SWITCHED_ON: (0x6F, 0x23),
    State402.OPERATION_ENABLED: (0x6F, 0x27),
    State402.QUICK_STOP_ACTIVE: (0x6F, 0x07),
    State402.FAULT_REACTION_ACTIVE: (0x4F, 0x0F),
    State402.FAULT: (0x4F, 0x08),
}


def decode_state(statusword: int) -> State402:
    """State from a statusword; ProtocolDecodeError if it matches no row of the table."""
    for state, (mask, value) in STATUSWORD_TABLE.items():
        if statusword & mask == value:
            return state
    raise ProtocolDecodeError(f"statusword 0x{statusword:04X} matches no CiA 402 state")


# --- host side: which controlword moves a drive towards a target state ----------------------

_S = State402
_C = Controlword

#: (from, to) -> controlword, for every direct transition (canopen p402 TRANSITIONTABLE).
TRANSITION_TABLE: dict[tuple[State402, State402], int] = {
    (_S.READY_TO_SWITCH_ON, _S.SWITCH_ON_DISABLED): _C.DISABLE_VOLTAGE,  # 7
    (_S.OPERATION_ENABLED, _S.SWITCH_ON_DISABLED): _C.DISABLE_VOLTAGE,  # 9
    (_S.SWITCHED_ON, _S.SWITCH_ON_DISABLED): _C.DISABLE_VOLTAGE,  # 10
    (_S.QUICK_STOP_ACTIVE, _S.SWITCH_ON_DISABLED): _C.DISABLE_VOLTAGE,  # 12
    (_S.NOT_READY_TO_SWITCH_ON, _S.SWITCH_ON_DISABLED): 0x00,  # 1, automatic
    (_S.FAULT_REACTION_ACTIVE, _S.FAULT): 0x00,  # 14, automatic
    (_S.SWITCH_ON_DISABLED, _S.READY_TO_SWITCH_ON): _C.SHUTDOWN,  # 2
    (_S.SWITCHED_ON, _S.READY_TO_SWITCH_ON): _C.SHUTDOWN,  # 6
    (_S.OPERATION_ENABLED, _S.READY_TO_SWITCH_ON): _C.SHUTDOWN,  # 8
    (_S.READY_TO_SWITCH_ON, _S.SWITCHED_ON): _C.SWITCH_ON,  # 3
    (_S.OPERATION_ENABLED, _S.SWITCHED_ON): _C.SWITCH_ON,  # 5
    (_S.SWITCHED_ON, _S.OPERATION_ENABLED): _C.ENABLE_OPERATION,  # 4
    (_S.QUICK_STOP_ACTIVE, _S.OPERATION_ENABLED): _C.ENABLE_OPERATION,  # 16
    (_S.OPERATION_ENABLED, _S.QUICK_STOP_ACTIVE): _C.QUICK_STOP,  # 11
    (_S.FAULT, _S.SWITCH_ON_DISABLED): _C.FAULT_RESET,  # 15
}

#: Next hop when there is no direct transition (canopen p402 NEXTSTATE2ANY, as a real map).
NEXT_HOP: dict[State402, State402] = {
    _S.NOT_READY_TO_SWITCH_ON: _S.SWITCH_ON_DISABLED,
    _S.FAULT: _S.SWITCH_ON_DISABLED,
    _S.QUICK_STOP_ACTIVE: _S.SWITCH_ON_DISABLED,
    _S.SWITCH_ON_DISABLED: _S.READY_TO_SWITCH_ON,
    _S.READY_TO_SWITCH_ON: _S.SWITCHED_ON,
    _S.SWITCHED_ON: _S.OPERATION_ENABLED,
    _S.FAULT_REACTION_ACTIVE: _S.FAULT,
}

#: Controlword that keeps a drive where it is.
HOLD: dict[State402, int] = {
    _S.NOT_READY_TO_SWITCH_ON: _C.DISABLE_VOLTAGE,
    _S.SWITCH_ON_DISABLED: _C.DISABLE_VOLTAGE,
    _S.READY_TO_SWITCH_ON: _C.SHUTDOWN,
    _S.SWITCHED_ON: _C.SWITCH_ON,
    _S.OPERATION_ENABLED: _C.ENABLE_OPERATION,
    _S.QUICK_STOP_ACTIVE: _C.QUICK_STOP,
    _S.FAULT_REACTION_ACTIVE: _C.DISABLE_VOLTAGE,
    _S.FAULT: _C.DISABLE_VOLTAGE,
}

_NOT_COMMANDABLE = (_S.NOT_READY_TO_SWITCH_ON, _S.FAULT_REACTION_ACTIVE, _S.FAULT)


def next_controlword(state: State402, target: State402, previous_controlword: int = 0) -> int:
    """Controlword to send now to move a drive in `state` one step towards `target`.

    Fault reset acts on a rising edge of bit 7, so if the previous controlword already had
    bit 7 set, this returns 0x00 first to re-arm the edge.
    """
    if target in _NOT_COMMANDABLE:
        raise TransitionError(f"state {target.label} cannot be entered on command")
    if state == target:
        return HOLD[state]
    hop = target if (state, target) in TRANSITION_TABLE else NEXT_HOP[state]
    controlword = TRANSITION_TABLE[(state, hop)]
    if controlword & FAULT_RESET_BIT and previous_controlword & FAULT_RESET_BIT:
        return _C.DISABLE_VOLTAGE
    return controlword


# --- device side: what a drive does on a controlword ----------------------------------------


def decode_command(controlword: int) -> Controlword | None:
    """Device command of a controlword per the CiA 402 command table (bit 7 high: none)."""
    if controlword & 0x80:
        return None
    if controlword & 0x02 == 0:
        return _C.DISABLE_VOLTAGE
    if controlword & 0x04 == 0:
        return _C.QUICK_STOP
    if controlword & 0x01 == 0:
        return _C.SHUTDOWN
    return _C.ENABLE_OPERATION if controlword & 0x08 else _C.SWITCH_ON


#: (state, command) -> new state for the drive; absent pairs leave the state unchanged.
DEVICE_TABLE: dict[tuple[State402, Controlword], State402] = {
    (_S.SWITCH_ON_DISABLED, _C.SHUTDOWN): _S.READY_TO_SWITCH_ON,  # 2
    (_S.READY_TO_SWITCH_ON, _C.SWITCH_ON): _S.SWITCHED_ON,  # 3
    (_S.READY_TO_SWITCH_ON, _C.ENABLE_OPERATION): _S.SWITCHED_ON,  # 3, then 4 next cycle
    (_S.READY_TO_SWITCH_ON, _C.DISABLE_VOLTAGE): _S.SWITCH_ON_DISABLED,  # 7
    (_S.READY_TO_SWITCH_ON, _C.QUICK_STOP): _S.SWITCH_ON_DISABLED,  # 7
    (_S.SWITCHED_ON, _C.ENABLE_OPERATION): _S.OPERATION_ENABLED,  # 4
    (_S.SWITCHED_ON, _C.SHUTDOWN): _S.READY_TO_SWITCH_ON,  # 6
    (_S.SWITCHED_ON, _C.DISABLE_VOLTAGE): _S.SWITCH_ON_DISABLED,  # 10
    (_S.SWITCHED_ON, _C.QUICK_STOP): _S.SWITCH_ON_DISABLED,  # 10
    (_S.OPERATION_ENABLED, _C.SWITCH_ON): _S.SWITCHED_ON,  # 5
    (_S.OPERATION_ENABLED, _C.SHUTDOWN): _S.READY_TO_SWITCH_ON,  # 8
    (_S.OPERATION_ENABLED, _C.DISABLE_VOLTAGE): _S.SWITCH_ON_DISABLED,  # 9
    (_S.OPERATION_ENABLED, _C.QUICK_STOP): _S.QUICK_STOP_ACTIVE,  # 11
    (_S.QUICK_STOP_ACTIVE, _C.DISABLE_VOLTAGE): _S.SWITCH_ON_DISABLED,  # 12
    (_S.QUICK_STOP_ACTIVE, _C.ENABLE_OPERATION): _S.OPERATION_ENABLED,  # 16 (option 5..8)
}


def device_transition(state: State402, controlword: int, previous_controlword: int) -> State402:
    """New drive state after applying `controlword` (the one applied before: `previous`).

    FAULT leaves only on the 0 -> 1 edge of bit 7 (transition 15). NOT READY and FAULT
    REACTION ACTIVE ignore the controlword; see `device_auto_transition`.
    """
    if state == _S.FAULT:
        rising = controlword & FAULT_RESET_BIT and not previous_controlword & FAULT_RESET_BIT
        return _S.SWITCH_ON_DISABLED if rising else _S.FAULT
    if state in (_S.NOT_READY_TO_SWITCH_ON, _S.FAULT_REACTION_ACTIVE):
        return state
    command = decode_command(controlword)
    if command is None:
        return state
    return DEVICE_TABLE.get((state, command), state)


def device_auto_transition(state: State402) -> State402:
    """Transitions a drive makes by itself once their action is done (1 and 14)."""
    if state == _S.NOT_READY_TO_SWITCH_ON:
        return _S.SWITCH_ON_DISABLED
    if state == _S.FAULT_REACTION_ACTIVE:
        return _S.FAULT
    return state


def device_fault(state: State402) -> State402:
    """State after a fault is detected (transition 13); a drive already in FAULT stays."""
    return state if state == _S.FAULT else _S.FAULT_REACTION_ACTIVE


#: States in which the power stage is on (torque can be produced or is being stopped).
POWER_ENABLED = frozenset({_S.OPERATION_ENABLED, _S.QUICK_STOP_ACTIVE, _S.FAULT_REACTION_ACTIVE})
_VOLTAGE_ENABLED = frozenset(
    {_S.READY_TO_SWITCH_ON, _S.SWITCHED_ON, _S.OPERATION_ENABLED, _S.QUICK_STOP_ACTIVE,
     _S.FAULT_REACTION_ACTIVE}
)

SW_VOLTAGE_ENABLED = 0x0010
SW_WARNING = 0x0080
SW_REMOTE = 0x0200
SW_TARGET_REACHED = 0x0400


def statusword_for(state: State402, *, warning: bool = False) -> int:
    """Statusword a drive reports in `state`: table value + voltage, remote, target reached."""
    word = STATUSWORD_TABLE[state][1] | SW_REMOTE | SW_TARGET_REACHED
    if state in _VOLTAGE_ENABLED:
        word |= SW_VOLTAGE_ENABLED
    if warning:
        word |= SW_WARNING
    return word
