"""The controller process: read feedback -> control step -> supervisor -> send torque, every
period, with every cycle accounted and handed to the recording/telemetry side.

The loop owns time (pacing.py); drives, controller and sink are injected, so the same loop
runs on the userspace bus, on vcan and on a real robot.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np

from controller.base import Measurement, Reference
from hil.pacing import Pacer
from hil.frames import FrameBuffer
from hil.record import cycle_dtype
from hil.stats import LatencyHistogram
from hil.torque_out import TorqueOut
from hil.softstart import blend
from hil.supervisor import FLAG_HELD, FLAG_SOFT_START, FLAG_STOPPING, FLAG_TORQUE_LIMITED, StaleHold, StopReason, \
    Supervisor, behind_schedule, controller_step

#: how often (cycles) the loop reads drive status for faults besides EMCY frames
DRIVE_CHECK_EVERY = 10
#: how often drive and bus status go to telemetry and the recording
STATUS_PERIOD_S = 0.5
#: lockstep: how long to wait for feedback that was already missing in the previous cycle
LOCKSTEP_RETRY_WAIT_S = 0.02
#: lockstep: the wait once a frame has been lost in this run (a lossy bus, an injected fault)
LOCKSTEP_LOSSY_WAIT_S = 0.1
#: realtime: how long from the cycle's start the loop waits for feedback, as a share of the
#: period (hil.config: [controller] collect_window). CiA 402 at 1 kHz needs 617 µs of wire time
#: per cycle in sequence (3 RPDO, SYNC, 3 TPDO1) plus the host's path: when that chain runs
#: longer than a period, waiting (the cycle overruns, is counted, and the schedule skips a slot)
#: beats declaring the feedback lost.
COLLECT_WINDOW = 0.9
#: computing before the SYNC: added to the compute's recent high when deciding whether the
#: feedback came in time for it (the gather and the first frames' encoding)
COMPUTE_MARGIN_NS = 20_000
#: controller steps run off the clock before the first deadline (results dropped: step is pure)
WARM_UP_STEPS = 50


@dataclass(frozen=True)
class JointMap:
    """Which slice of the arm's joint vector each CyclicBus owns."""

    indices: tuple[tuple[int, ...], ...]


@dataclass
class LoopResult:
    cycles: int = 0
    missed_deadlines: int = 0
    missing_frames: int = 0
    late: LatencyHistogram = field(default_factory=LatencyHistogram)
    compute: LatencyHistogram = field(default_factory=LatencyHistogram)
    io: LatencyHistogram = field(default_factory=LatencyHistogram)
    #: wake-up to the end of the cycle's hand-off (record + frames to the sink, remote
    #: commands): the loop's whole work per cycle, what telemetry and recording can add to;
    #: computing before the SYNC, less the waits for the feedback and for the SYNC's deadline
    busy: LatencyHistogram = field(default_factory=LatencyHistogram)
    stop_reason: StopReason = StopReason.NONE
    stop_detail: str = ""
    interrupted: bool = False
    frames_overflow: int = 0
    torque_limited_cycles: int = 0
    skipped_cycles: int = 0  # deadlines skipped after a stall (counted in missed_deadlines too)
    slots: int = 0  # schedule slots covered (cycles + skipped)
    #: cycles whose command was computed before their SYNC (compute_lead; the rest after it)
    computed_before_sync: int = 0
    elapsed_s: float = 0.0


class ControlLoop:
    def __init__(self, *, buses: Sequence[Any], joint_map: JointMap, controller: Any, reference: Callable[[float], Reference],
                 supervisor: Supervisor, pacer: Pacer, sink: Any, frames: FrameBuffer, n_joints: int,
                 collect_timeout_s: float, lockstep: bool,
                 progress: Callable[[int, int], None] | None = None, soft_start_s: float = 0.0,
                 remote: Any = None, command_lag: Sequence[int] = (), collect_window: float = COLLECT_WINDOW,
                 stale_hold: StaleHold | None = None, compute_lead: float = 0.0) -> None:
        self.buses = list(buses)
        self.map = joint_map
        self.controller = controller
        self.reference = reference
        self.supervisor = supervisor
        self.pacer = pacer
        self.sink = sink
        self.frames = frames
        self.n = n_joints
        self.collect_timeout_s = collect_timeout_s
        self.lockstep = lockstep
        self.progress = progress
        self.soft_start_s = soft_start_s
        self._emcy_seen = 0
        self.remote = remote  # hil.remote.RemoteControl: authenticated commands, applied between cycles
        self.collect_window = collect_window
        # every bus can take its feedback before its SYNC (CiA 402, overlapped): compute first
        self._sync_last = bool(self.buses) and compute_lead > 0 and all(
            getattr(b, "feedback_before_sync", False) for b in self.buses)
        self.compute_lead = compute_lead
        # starts at the whole lead (the first cycles compute after the SYNC) and comes down to
        # what the compute takes within a few hundred cycles
        self._compute_budget_ns = int(compute_lead * self.pacer.period_ns)
        self._lossy_lockstep = False  # lockstep, a frame was lost: compute after the SYNC from now on
        self._feedback_late = False  # the last cycle's feedback was not all in before its SYNC
        # the command on stale feedback (default: the last one held, no decay)
        self.stale_hold = stale_hold or StaleHold(n_joints, None, hold_cycles=0, decay_cycles=1.0)
        self.q_start: np.ndarray | None = None
        self.stop_requested = False
        # preallocated per-cycle buffers: nothing below allocates per cycle but numpy temporaries
        self.q = np.zeros(n_joints)
        self.dq = np.zeros(n_joints)
        self.tau_meas = np.full(n_joints, np.nan)
        self.tau_cmd = np.zeros(n_joints)
        self._parts = [(np.zeros(len(ix)), np.zeros(len(ix)), np.zeros(len(ix)), np.array(ix)) for ix in joint_map.indices]
        #: when each bus's torque goes out: on the next deadline (lag 1), or after the compute
        self.torque_out = TorqueOut(self.buses, [ix for *_, ix in self._parts], command_lag)
        self.record = np.zeros(1, dtype=cycle_dtype(n_joints))

    def request_stop(self) -> None:
        self.stop_requested = True

    def _missing_joints(self) -> list[str]:
        """The joints without fresh feedback, per bus (for a lost-feedback stop's message)."""
        names: list[str] = []
        for bus in self.buses:
            missing = getattr(bus, "missing_joints", None)
            names += [f"{n} on {bus.name}" for n in missing()] if missing is not None else []
        return names

    def _warm_up(self, state: Any, dt: float) -> None:
        """The reference and the controller's step, run before the clock starts: the first cycle
        otherwise pays for cold code and caches (measured: cycle 0's compute ~300 µs against
        ~90 µs after, which at 1.5 kHz and above overran the first cycles of every run)."""
        measurement = Measurement(self.q.copy(), self.dq.copy())
        for _ in range(WARM_UP_STEPS):
            self.controller.step(state, measurement, self.reference(0.0), dt)

    def _gather(self) -> None:
        for bus, (q, dq, tau, ix) in zip(self.buses, self._parts):
            bus.feedback(q, dq, tau)
            self.q[ix] = q
            self.dq[ix] = dq
            self.tau_meas[ix] = tau

    def _check_drives(self, k: int) -> None:
        """Bus-off (from error frames) and drive faults (EMCY, statusword, MIT error) stop the robot.

        Bus-off is checked every cycle; drive status (a copy per drive) every DRIVE_CHECK_EVERY
        cycles, or at once when an EMCY came in: a faulted drive has already cut its own torque.
        """
        for bus in self.buses:
            counters = bus.counters
            if counters.bus_off:
                self.supervisor.bus_error(f"bus {bus.name}: bus-off (error frame CAN_ERR_BUSOFF)")
        emcy = sum(bus.counters.emcy for bus in self.buses)
        if k % DRIVE_CHECK_EVERY and emcy == self._emcy_seen:
            return
        self._emcy_seen = emcy
        for bus in self.buses:
            for status in bus.statuses():
                if status.fault:
                    self.supervisor.drive_fault(f"{status.joint} (node {status.node_id}): "
                                                f"{status.fault_text or status.state}")

    def _publish_status(self, k: int) -> None:
        """Drive states and bus counters, a few times a second: slow data, off the fast path.

        Sent periodically, not only on change, so a monitor that joins late sees them too.
        """
        stamp = self.pacer.stamp_ns(k)
        for i, bus in enumerate(self.buses):
            c = bus.counters
            busy = float(self.frames.busy_by_bus[i]) if i < self.frames.busy_by_bus.size else 0.0
            self.sink.submit_bus_status(bus.name, {
                "frames_tx": c.frames_tx, "frames_rx": c.frames_rx, "missing": c.missing,
                "malformed": c.malformed, "unknown": c.unknown, "error_frames": c.error_frames,
                "bus_off": c.bus_off, "busy_s": busy}, stamp)
            for st in bus.statuses():
                self.sink.submit_drive_status(st.joint, {
                    "node_id": st.node_id, "lifecycle": st.lifecycle.name, "state": st.state,
                    "fault": st.fault, "fault_text": st.fault_text, "error_code": st.last_error_code}, stamp)

    def _collect(self, deadline: float) -> int:
        missing = 0
        for bus in self.buses:
            missing += bus.collect(deadline)
        return missing

    def _io_deadline(self, lockstep_wait_s: float, t_sync: float) -> float:
        """Until when collect waits for feedback (time.monotonic() seconds).

        lockstep: ``lockstep_wait_s`` from now, for the plant. realtime: the replies need their
        wire time after the SYNC (or the cycle's start) at ``t_sync``, wherever in the period
        that was: a late cycle overruns (counted; the next deadline is then skipped) rather than
        run on feedback it did not wait for.
        """
        if self.lockstep:
            return time.monotonic() + lockstep_wait_s
        return t_sync + self.collect_window * self.pacer.period_ns / 1e9

    def _feedback_before_sync(self, k: int, lockstep_wait_s: float) -> tuple[int, bool, int, int]:
        """compute_lead: open cycle k without its SYNC and wait for the previous SYNC's answers
        until the compute must start to end by the deadline (lockstep: until the plant answered).

        Returns (missing, whether the SYNC is still to go, ns waited for the SYNC's deadline, ns
        spent waiting for the answers). Not in time: SYNC on its deadline, then wait on and
        compute as without the lead. In lockstep, once a frame is lost, the cycles that follow
        compute after their SYNC: a lost answer is only replaced by the answer to the cycle's own
        SYNC, and waiting for it before the SYNC cost a timeout per loss.
        """
        for bus in self.buses:
            bus.take_feedback()
        compute_by = self.pacer.deadline_ns(k) - self._compute_budget_ns
        t_f0 = time.monotonic_ns()
        missing = self._collect(time.monotonic() + lockstep_wait_s if self.lockstep else compute_by / 1e9)
        t_f1 = time.monotonic_ns()
        self._lossy_lockstep = self.lockstep and missing > 0
        self._feedback_late = missing > 0
        if not missing and (self.lockstep or t_f1 <= compute_by):
            return 0, True, 0, t_f1 - t_f0
        self.pacer.wait(k)
        t_sync = time.monotonic_ns()
        for bus in self.buses:
            bus.begin_cycle()
        missing = self._collect(self._io_deadline(LOCKSTEP_RETRY_WAIT_S, t_sync / 1e9))
        return missing, False, t_sync - t_f1, t_f1 - t_f0

    def run(self, n_cycles: int | None) -> LoopResult:
        """Run until n_cycles (None: until stopped), a stop request or a supervisor stop."""
        res = LoopResult()
        out = self.torque_out
        out.reset()
        dt = self.pacer.period_ns / 1e9
        state = self.controller.initial_state()
        rec = self.record[0]
        period_ns = self.pacer.period_ns
        started = time.monotonic()
        self.frames.sink = self.sink
        self.frames.flush()  # start-up traffic (NMT, SDO, enable sequence) is recorded too
        if not self.lockstep:
            self._warm_up(self.controller.initial_state(), dt)
        self.pacer.start()
        k = 0  # schedule slot: deadline k is base + k * period
        seq = 0  # cycles actually run (contiguous in the recording)
        last_step_k = -1  # slot of the controller's last step
        prev_k = -1  # slot of the previous cycle, whose frames this cycle's feedback answers
        missing_before = 0
        lockstep_wait = self.collect_timeout_s
        progress_every = max(1, int(0.1 / dt))
        next_progress = progress_every
        status_every = max(1, int(STATUS_PERIOD_S / dt))
        next_status = 0
        # CiA 402, overlapped: wake `lead` before the deadline, take the feedback (the previous
        # SYNC's answers) and compute; SYNC and the commands then go out back to back on it
        lead_ns = int(self.compute_lead * period_ns) if self._sync_last else 0
        # realtime: the last two cycles overran their period, so the wire's backlog is not
        # draining by itself; the buses then hold back commands (hil.supervisor.behind_schedule)
        behind = overran = False  # overran: the last cycle did
        while not self.stop_requested and (n_cycles is None or k < n_cycles):
            # an answer that was late for the last cycle's compute is taken after its SYNC, so this
            # cycle's one comes after this SYNC too (collect): wake on the deadline, as without the lead
            late = self.pacer.wait(k, 0 if self._feedback_late else lead_ns)
            if not self.lockstep and late >= period_ns:
                # woke a whole period (or more) late: those deadlines are gone. Running them
                # back to back would leave no time for the drives to answer; skip to the current
                # slot, count the skipped ones as missed and keep the schedule.
                skipped = late // period_ns
                k += skipped
                late -= skipped * period_ns
                res.missed_deadlines += skipped
                res.skipped_cycles += skipped
                if n_cycles is not None and k >= n_cycles:
                    break
            t_io0 = time.monotonic_ns()
            self.frames.reset(seq)  # frames carry the record's seq, like everything recorded
            # lockstep waits for the plant (determinism), but not again and again for a frame
            # that did not come last cycle: a dead drive must not stall the loop
            if self.lockstep and missing_before:  # frames do get lost on this bus: stop waiting long
                lockstep_wait = min(lockstep_wait, LOCKSTEP_LOSSY_WAIT_S)
            wait_s = lockstep_wait if not missing_before else LOCKSTEP_RETRY_WAIT_S
            waited_ns = idle_ns = 0
            sync_pending = self._sync_last and not self._lossy_lockstep
            if sync_pending:
                missing, sync_pending, waited_ns, idle_ns = self._feedback_before_sync(k, wait_s)
            else:
                t_sync = time.monotonic()
                for bus in self.buses:
                    bus.begin_cycle()
                if out.ahead:  # the previous cycle's command, on the deadline, before the feedback
                    out.on_deadline(self.tau_cmd, behind=behind)
                missing = self._collect(self._io_deadline(wait_s, t_sync))
            missing_before = missing
            self._gather()
            self._check_drives(k)
            t_c0 = time.monotonic_ns()
            t = self.pacer.loop_time(k)
            ref = self.reference(t)
            soft = 0
            if self.soft_start_s > 0.0:
                if self.q_start is None:
                    self.q_start = self.q.copy()
                if t < self.soft_start_s:
                    ref = blend(ref, self.q_start, t, self.soft_start_s)
                    soft = FLAG_SOFT_START
            reason = self.supervisor.check_feedback(self.q, self.dq, missing, self._missing_joints)
            # the controller gets the time that really passed since its last step (ros2_control
            # #1574), bounded; on stale feedback it is not stepped and the last command is held
            step_dt = controller_step(missing, k, last_step_k, dt, prev_k)
            if step_dt is None:
                tau_ctrl = self.stale_hold.torque(self.q)
                soft |= FLAG_HELD
            else:
                tau_ctrl, state = self.controller.step(state, Measurement(self.q.copy(), self.dq.copy()), ref, step_dt)
                self.stale_hold.stepped(tau_ctrl)
                last_step_k = k
            flags = self.supervisor.limit_torque(tau_ctrl, self.tau_cmd) | soft
            if flags & FLAG_TORQUE_LIMITED and self.supervisor.torque_limited_cycles == 1:
                limited = [n for n, a, b in zip(self.supervisor.joint_names, tau_ctrl, self.tau_cmd) if a != b]
                self.sink.submit_event("warning", "supervisor", f"torque saturated at the limit on {', '.join(limited)} "
                                       f"(cycle {k}); later saturations are flagged per cycle", self.pacer.stamp_ns(k))
            if reason is not StopReason.NONE or self.supervisor.reason is not StopReason.NONE:
                self.tau_cmd[:] = 0.0
                flags |= FLAG_STOPPING
                out.ahead_now(self.tau_cmd)  # the zero command goes out now, not on the next deadline
            t_c1 = time.monotonic_ns()
            if self._sync_last:  # what the compute took, held at its recent high: when it must start
                self._compute_budget_ns = max(t_c1 - t_c0 + COMPUTE_MARGIN_NS,
                                              self._compute_budget_ns - self._compute_budget_ns // 32)
            if sync_pending:  # SYNC on its deadline, the commands right behind it
                self.pacer.wait(k)
                waited_ns = time.monotonic_ns() - t_c1
                for bus in self.buses:
                    bus.begin_cycle()
                res.computed_before_sync += 1
            # the lag-1 buses' frames encoded for the next deadline; behind schedule, the lag-0
            # buses that can hold this cycle's commands back (never a stop's zero command)
            out.after_compute(self.tau_cmd, behind=behind and not flags & FLAG_STOPPING)
            t_end = time.monotonic_ns()
            compute_ns = t_c1 - t_c0
            io_ns = (t_c0 - t_io0) + (t_end - t_c1) - waited_ns
            overrun = (not self.lockstep) and (t_end > self.pacer.deadline_ns(k) + period_ns)
            rec["seq"] = seq
            rec["stamp_ns"] = self.pacer.stamp_ns(k)
            rec["t"] = t
            rec["late_ns"] = late
            rec["io_ns"] = io_ns
            rec["compute_ns"] = compute_ns
            rec["missing"] = missing
            rec["overrun"] = overrun
            rec["flags"] = flags
            rec["q"] = self.q
            rec["dq"] = self.dq
            rec["tau_meas"] = self.tau_meas
            rec["q_d"] = ref.q
            rec["dq_d"] = ref.dq
            rec["ddq_d"] = ref.ddq
            rec["e"] = state.e
            rec["s"] = state.s
            rec["k"] = state.k
            rec["integral"] = state.integral
            rec["tau_ctrl"] = tau_ctrl
            rec["tau_cmd"] = self.tau_cmd
            self.sink.submit_cycle(rec)
            self.frames.flush()
            if self.remote is not None:
                self.remote.apply_pending(self, rec["stamp_ns"])
            res.busy.add(time.monotonic_ns() - t_io0 - waited_ns - idle_ns)
            res.late.add(late)
            res.compute.add(compute_ns)
            res.io.add(io_ns)
            res.missing_frames += missing
            res.missed_deadlines += int(overrun or late > period_ns)
            behind, overran = behind_schedule(overrun, overran), overrun
            prev_k = k
            k += 1
            seq += 1
            if k >= next_status:
                self._publish_status(k)
                next_status = k + status_every
            if self.progress is not None and k >= next_progress:
                self.progress(k, n_cycles or 0)
                next_progress = (k // progress_every + 1) * progress_every
            if self.supervisor.reason is not StopReason.NONE:
                break
        res.cycles = seq
        res.slots = k
        res.stop_reason = self.supervisor.reason
        res.stop_detail = self.supervisor.detail
        res.interrupted = self.stop_requested
        res.frames_overflow = self.frames.overflow
        res.torque_limited_cycles = self.supervisor.torque_limited_cycles
        res.elapsed_s = time.monotonic() - started
        return res
