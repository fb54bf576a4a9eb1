"""The plant emulator's realtime MIT path: each command answered from the arm predicted to its
arrival, the exact integration of the round's spans after (virtual_bus/mit_realtime.py has the
rules and the prediction).

A mixin of virtual_bus.emulator.Emulator, as emulator_loop is: it works on the emulator's arm,
drives and state (`plant`, `_mit_spans`, `_mit_pred`, `_mit_catch_up_at`, the brakes) and costs
no extra call per frame. virtual_bus/mit_server.py serves the same steady state compiled, and
tests/test_mit_server.py holds the two to the same answers bit for bit.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import can
import numpy as np

# MIT_PREDICT_MAX_S is read from this module's namespace at each frame (and by
# Emulator._compiled_server), so setting virtual_bus.emulator_mit.MIT_PREDICT_MAX_S changes it
# (tests/test_mit_realtime_emulator.py)
from virtual_bus.mit_realtime import MIT_CATCH_UP_S, MIT_PREDICT_MAX_S, event_within, is_special, predicted

if TYPE_CHECKING:
    from virtual_bus.emulator_types import EmulatedBus


class MitRealtimePath:
    """Emulator's realtime MIT frames (module doc)."""

    def _handle_mit_realtime(self, eb: EmulatedBus, msg: can.Message, now: float) -> bool:
        """One frame on a realtime MIT bus (virtual_bus/mit_realtime.py): answered from the arm
        predicted to `now`; the exact integration of the spans since the arm's integrated time,
        each on the torques that held over it, waits until the command round is complete (or
        the arm is idle, or must be exact). Returns whether the frame completed a command round."""
        t = now - self._t0
        if (not self._released or is_special(msg) or t - self.plant.t > MIT_PREDICT_MAX_S
                or event_within(self.plant, self._faults, t - self.plant.t)):
            self._flush_spans()
            self._advance_realtime(now)  # integrate first, exactly
            self._publish_state()
            self._mit_catch_up_at = now + MIT_CATCH_UP_S
            return bool(eb.group.handle(msg, now))
        if self._mit_spans:
            t_last, q, dq = self._mit_pred
        else:  # a round begins: the brakes as a drive left them (a plain command changes none)
            self._update_brakes()
            t_last, q, dq = self.plant.t, None, None
        held = self._torques().copy()  # the torques since t_last, until this frame
        if t > t_last:
            if q is None:
                q, dq = self.plant.q, self.plant.dq
            q, dq = self._predicted(t_last, q, dq, t - t_last, held)
            self._mit_spans.append((t, held))
            self._mit_pred = (t, q, dq)
        if q is not None:
            self._publish(q, dq)
        done = bool(eb.group.handle(msg, now))
        if done:
            self._flush_spans()
        self._mit_catch_up_at = now + MIT_CATCH_UP_S
        return done

    def _flush_spans(self) -> None:
        """Integrate the arm exactly over the spans the answers were predicted for."""
        if not self._mit_spans:
            return
        for t_end, tau in self._mit_spans:
            self.plant.advance_to(t_end, tau)
            self._apply_brakes()
        self._mit_spans.clear()
        self._publish_state()

    def _predicted(self, t: float, q: np.ndarray, dq: np.ndarray, span: float,
                   tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The arm `span` after state (t, q, dq) on `tau`, the braked joints held: every answer's
        prediction goes through here (mit_realtime.predicted), so a test can watch them."""
        return predicted(self.plant, self._braked, t, q, dq, span, tau)
