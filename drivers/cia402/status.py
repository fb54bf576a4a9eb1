"""What a drive's statusword, EMCY and heartbeat mean for its DriveStatus (the supervisor's view).

Pure (no bus, no clock): drivers.cia402.drive.Cia402Bus decodes the frames and keeps the last
402 and NMT state per drive, and when each heartbeat came (drivers/cia402/heartbeat.py); these
functions only update the status record in place, or decide from times they are given.
"""
from __future__ import annotations

from drivers.base import DriveLifecycle, DriveStatus
from drivers.cia402.codec import EmcyFrame, NmtState
from drivers.cia402.statemachine import State402


def on_state_change(status: DriveStatus, state: State402) -> None:
    """A new 402 state: FAULT (or leaving OPERATION ENABLED while active) marks the drive faulted."""
    status.state = state.label
    if state in (State402.FAULT, State402.FAULT_REACTION_ACTIVE):
        status.fault = True
        status.fault_text = status.fault_text or f"drive reports {state.label}"
        if status.lifecycle != DriveLifecycle.FINALIZED:
            status.lifecycle = DriveLifecycle.FAULT
    elif status.lifecycle == DriveLifecycle.ACTIVE and state != State402.OPERATION_ENABLED:
        status.fault = True
        status.fault_text = f"drive left OPERATION ENABLED: now {state.label}"
        status.lifecycle = DriveLifecycle.FAULT


def on_emcy(status: DriveStatus, frame: EmcyFrame, state: State402 | None) -> None:
    """An EMCY sets the fault; its reset clears it unless the statusword still says FAULT."""
    status.last_error_code = frame.code
    if frame.is_reset:
        if state not in (State402.FAULT, State402.FAULT_REACTION_ACTIVE):
            status.fault, status.fault_text = False, ""
    else:
        status.fault = True
        status.fault_text = f"EMCY 0x{frame.code:04X} {frame.text} (register 0x{frame.register:02X})"


def on_heartbeat(status: DriveStatus, state: NmtState) -> None:
    """An active drive that is no longer OPERATIONAL (rebooted, stopped) is faulted."""
    if status.lifecycle == DriveLifecycle.ACTIVE and state != NmtState.OPERATIONAL:
        status.fault = True
        status.fault_text = "drive rebooted (boot-up)" if state == NmtState.BOOT_UP else f"drive NMT {state.name}"
        status.lifecycle = DriveLifecycle.FAULT


def heartbeat_overdue(last_heard_s: float, now_s: float, timeout_ms: int) -> bool:
    """Has a producer last heard at last_heard_s been silent longer than timeout_ms at now_s?

    The CiA 301 consumer rule, on whatever clock the caller keeps (drivers/cia402/heartbeat.py
    says which); 0 ms is off.
    """
    return timeout_ms > 0 and (now_s - last_heard_s) * 1000.0 > timeout_ms


def on_heartbeat_silence(status: DriveStatus, *, bus: str, silence_s: float, timeout_ms: int) -> None:
    """An active drive whose heartbeat is overdue is faulted (the supervisor stops on it). The
    text names the bus and the times; the joint and node are the status's own (the loop's stop
    message puts them in front, as for every drive fault)."""
    if status.lifecycle != DriveLifecycle.ACTIVE:
        return
    status.fault = True
    status.fault_text = (
        f"no heartbeat on {bus} for {silence_s * 1000.0:.0f} ms (heartbeat timeout {timeout_ms} ms)"
    )
    status.lifecycle = DriveLifecycle.FAULT
