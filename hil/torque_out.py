"""When each bus's share of a cycle's torque goes on the wire (hil.buses.command_lag), for the loop.

Lag 1 (MIT, overlapped schedule): the command computed in a cycle goes out as the next cycle
opens, on its deadline, before the replies to the last one are read, so the compute overlaps
the wire. The frames are encoded right after the compute (MitBus.prepare_torques), so that the
deadline only sends them: the commands reach the wire ~20 µs sooner on this machine (the Python
encode no longer sits between the deadline and the first send) and the deadline's work is the
sends alone. Lag 0 (CiA 402, or sequential): sent right after the compute.
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np


class TorqueOut:
    """The buses' torque sends by lag; `index[i]`: bus i's joints in the arm's torque vector."""

    def __init__(self, buses: Sequence[Any], index: Sequence[np.ndarray], command_lag: Sequence[int] = ()) -> None:
        lags = tuple(command_lag) or (0,) * len(buses)
        if len(lags) != len(buses) or not set(lags) <= {0, 1}:
            raise ValueError(f"command_lag: one 0 or 1 per bus ({len(buses)}), got {lags}")
        for bus, lag in zip(buses, lags):  # its replies are due a cycle later only if it knows
            ahead = getattr(bus, "commands_ahead", False)
            if ahead != bool(lag):
                raise ValueError(f"command_lag {lag} on bus {getattr(bus, 'name', '?')}, whose commands_ahead is "
                                 f"{ahead}: the two must agree")
        self.buses, self.index = tuple(buses), tuple(index)
        self.ahead = tuple(i for i, lag in enumerate(lags) if lag)  # sent on the next deadline
        self.after = tuple(i for i, lag in enumerate(lags) if not lag)  # sent right after the compute
        #: per ahead bus: whether it can hold its next commands encoded (MitBus.prepare_torques)
        self._prepares = tuple(hasattr(self.buses[i], "prepare_torques") and hasattr(self.buses[i], "send_prepared")
                               for i in self.ahead)
        self._armed = False  # the ahead buses that prepare hold their next commands, encoded
        #: per after bus: whether its send_torques can hold a cycle's commands back when behind
        self._holds = tuple(getattr(self.buses[i], "holds_when_behind", False) is True for i in self.after)

    def reset(self) -> None:
        """A new run: nothing prepared yet (the first deadline encodes and sends)."""
        self._armed = False

    def on_deadline(self, tau: np.ndarray, *, behind: bool = False) -> None:
        """The ahead buses' commands: the ones prepared after the last compute; encoded here by a
        bus that cannot prepare them, and at the first deadline. ``behind``: the last two cycles
        overran; a bus that prepares holds back the commands of motors that still owe their
        last answer, so that the wire catches up at once (drivers.mit.accounting)."""
        for i, prepares in zip(self.ahead, self._prepares):
            if self._armed and prepares:
                self.buses[i].send_prepared(behind=behind)
            else:
                self.buses[i].send_torques(tau[self.index[i]])
        self._armed = False

    def after_compute(self, tau: np.ndarray, *, behind: bool = False) -> None:
        """The other buses' commands go out; the ahead buses' are encoded for the next deadline.
        ``behind``: the last two cycles overran; a bus that can (Cia402Bus.send_torques) holds
        this cycle's commands back, so that its wire catches up at once."""
        for i, holds in zip(self.after, self._holds):
            if holds:
                self.buses[i].send_torques(tau[self.index[i]], behind=behind)
            else:
                self.buses[i].send_torques(tau[self.index[i]])
        for i, prepares in zip(self.ahead, self._prepares):
            if prepares:
                self.buses[i].prepare_torques(tau[self.index[i]])
        self._armed = bool(self.ahead)

    def ahead_now(self, tau: np.ndarray) -> None:
        """The ahead buses' commands out at once (a stop's zero torque does not wait a cycle)."""
        for i in self.ahead:
            self.buses[i].send_torques(tau[self.index[i]])
