"""Per-motor reply accounting of one MIT bus: the replies each motor owes, and limp motors.

No bus, no clock: drivers.mit.drive.MitBus tells it what it sent and read, and when a deadline
passed; this module decides which motors are missing and which replies are lost.

Matching replies to commands: MIT frames carry no sequence number, but a motor answers every
frame it gets exactly once, and one bus keeps their order. So the driver counts, per motor, the
replies it is owed (frames sent minus replies read): the cycle's feedback is in when every motor
owes nothing, i.e. its last reply read answers its last command. A reply that misses its
deadline stays owed, so the next cycle waits for it *and* for the answer to the newer command,
and takes the newer one. (Taking the first reply of a cycle as "the" reply instead would, after
one late reply, read every later cycle's feedback one command behind, for good: each miss would
add a period of delay until the loop goes unstable.)

At the deadline, a motor that still owes is missing (``counters.missing``: the loop holds its
torque) unless it owes only the answer to the last command and did answer during the cycle:
then the reply read answers the command before, one period older than usual, and is used.

A reply that never comes (lost on the wire) cannot be told from a late one by counting alone,
and must not be waited for forever. A motor that answers in every cycle yet still owes at
``LOST_AFTER`` deadlines in a row has its debt written off (``counters.extra
["replies_written_off"]``), but the next collect still waits (to its deadline, and without
calling the motor missing) for as many replies more: if they were late, they come, and the
newest reply is again the answer to the last command; if they were lost, they are forgotten
at that deadline. A motor that still owes at a deadline long after its last command (``overdue``:
drivers.mit.drive.LOST_AFTER_S, the long waits of lockstep) has its debt written off and
forgotten at once. A reply that comes when none is owed or awaited is counted
(``"late_replies"``) and taken: it is the newest state; and while written-off replies are
unaccounted for, ``collect`` also reads what is already queued once its wait is over, so that
a written-off reply that came after all cannot leave the answer to the last command unread
behind it.

Commands sent ahead (the overlapped schedule: a cycle sends its commands first and then
collects the answers to the previous cycle's): their replies are not due at this cycle's
deadline but at the next one (``sent(i)`` with ``ahead``): they are held apart until
``begin_cycle`` makes them due, and a reply that comes while only they are outstanding answers
one of them early (the newest state). So the collect waits for exactly the answers to the
last cycle's commands, however close behind them the new ones go out.

Behind schedule (the loop's last two cycles overran their period: the wire's backlog is not
draining by itself), a motor that still owes the answer to its last command gets no new one at
this deadline (``hold_owing``, counted in ``counters.extra["commands_held"]``), unless its
command was held at the last deadline too. A command queued behind an unanswered one reaches
its motor late, and its answer makes the next cycle late in turn: on a bus near its limit such
a backlog drains only by the period's spare wire time per cycle (at 96 % of the MIT limit,
~25 µs), so one stall of the host became twenty late cycles. Held, the motor keeps its last
command one period more (as it would until its watchdog), the wire is free for the owed
answers, and the next cycle's feedback of that motor is stale (missing: the loop holds its
torque, as for a command that could not be sent). After a single overrun the backlog drains
within a period at lower rates, and holding would only cost that stale cycle. Never
twice in a row, so a motor that stopped answering still gets every other command.

Every frame of a 1 kHz loop passes through here, so the state is plain lists and ints updated
in place, and each frame costs one method call (``expect`` or ``on_reply``).
"""
from __future__ import annotations

from typing import Sequence

from drivers.base import BusCounters
from drivers.mit.models import MitMotor

__all__ = ["ReplyAccounts", "LOST_AFTER", "LIMP_REPLIES", "LIMP_RATIO", "LIMP_FLOOR"]

#: Deadlines in a row at which a motor that did answer still owes a reply before that reply is
#: written off as lost (see module doc). After a stall the backlog of replies takes cycles to
#: drain (at 1 Mbit/s the bus has ~40 % to spare for it), answering about one per cycle: too
#: few deadlines here take such late replies for lost, and then a late one for the answer to
#: the next command (2 did, in a realtime demo with 4 ms wire stalls; a lost reply, rare on
#: CAN, costs this many waits to the deadline).
LOST_AFTER = 4

#: A motor that answers but applies no torque (a CubeMars 6-byte reply carries no error code, so
#: a faulted AK motor just reports 0 N·m): faulted after this many replies in a row that report
#: less than LIMP_RATIO of a command of at least LIMP_FLOOR of the motor's torque range.
LIMP_REPLIES = 50
LIMP_RATIO = 0.1
LIMP_FLOOR = 0.05


class ReplyAccounts:
    """What the motors of one bus owe, and whether they answer without producing torque.

    Read by MitBus (never written): ``n_missing`` (motors that owe a reply), ``n_extra``
    (motors with written-off replies the current collect still waits for) and ``unaccounted``
    (written-off replies not seen since: read what is queued after the wait).

    :param motors: the bus's motors, in joint order (their torque ranges set the limp floor).
    :param counters: the bus's counters (late and written-off replies are counted in ``extra``).
    :param ahead: cyclic commands go out before the collect of their cycle; their replies are
        due at the next cycle's (module doc).
    """

    __slots__ = ("n_missing", "n_extra", "unaccounted", "ahead", "_n", "_counters", "_owed", "_heard", "_short",
                 "_stale", "_extra", "_irregular", "_unsent", "_any_unsent", "_limp", "_limp_floor", "_early",
                 "_any_early", "_unsent_early", "_any_unsent_early", "_held", "_any_held")

    def __init__(self, motors: Sequence[MitMotor], counters: BusCounters, *, ahead: bool = False) -> None:
        self.ahead = ahead
        self._n = len(motors)
        self._counters = counters
        # per motor: the command (joint side) below which a reply's torque is not judged
        self._limp_floor = [LIMP_FLOOR * max(-m.ranges.t_min, m.ranges.t_max) * m.gear_ratio for m in motors]
        self.reset()

    def reset(self) -> None:
        """Nothing owed, nothing stale (start, stop: what comes before answers an old session)."""
        n = self._n
        self._owed = [0] * n  # per motor: frames sent that it has not answered yet
        self._heard = [False] * n  # per motor: a reply read in this collect
        self._short = [0] * n  # per motor: deadlines in a row at which it answered yet still owed
        self._stale = [False] * n  # per motor: missing at the last deadline
        self.n_missing = 0
        self._extra = [0] * n  # per motor: written-off replies this collect still waits for
        self.n_extra = 0
        self.unaccounted = 0
        self._irregular = False  # stale flags or short counts set at a deadline: to clear at a clean one
        self._unsent = [False] * n  # per motor: its last command could not be sent
        self._any_unsent = False
        self._early = [0] * n  # ahead: per motor, this cycle's commands (replies due next cycle) not answered
        self._any_early = False
        self._unsent_early = [False] * n  # ahead: per motor, this cycle's command could not be sent
        self._any_unsent_early = False
        self._limp = [0] * n  # per motor: replies in a row that reported (almost) none of the command
        self._held = [False] * n  # per motor: its command was held back at the last deadline
        self._any_held = False

    def expect(self, i: int) -> None:
        """A frame went out to motor i: it owes one more reply."""
        if not self._owed[i]:
            self.n_missing += 1
        self._owed[i] += 1

    def sent(self, i: int) -> None:
        """A cyclic command went out to motor i: its reply is due at this cycle's deadline, or
        (``ahead``) at the next one's."""
        if self.ahead:
            self._early[i] += 1
            self._any_early = True
        else:
            self.expect(i)

    def begin_cycle(self) -> None:
        """ahead: a new cycle; the replies to the last cycle's commands are now due."""
        if not self.ahead:
            return
        if self._any_early:
            owed, early = self._owed, self._early
            for i, n in enumerate(early):
                if n:
                    if not owed[i]:
                        self.n_missing += 1
                    owed[i] += n
                    early[i] = 0
            self._any_early = False
        if self._any_unsent or self._any_unsent_early:
            self._unsent, self._unsent_early = self._unsent_early, [False] * self._n
            self._any_unsent, self._any_unsent_early = self._any_unsent_early, False

    def begin_commands(self) -> None:
        """A new round of cyclic commands: forget which of the last round could not be sent
        (ahead: begin_cycle does, a cycle later)."""
        if self._any_unsent and not self.ahead:
            self._unsent = [False] * self._n
            self._any_unsent = False

    def not_sent(self, i: int) -> None:
        """Motor i's cyclic command is not on the wire: no answer to wait for, but the feedback
        of the cycle its answer was due in is stale."""
        if self.ahead:
            self._unsent_early[i] = True
            self._any_unsent_early = True
            return
        self._unsent[i] = True
        self._any_unsent = True

    def hold_owing(self) -> tuple[int, ...]:
        """Behind schedule, after ``begin_commands``: the motors whose new command waits a cycle
        (module doc); each is marked as not sent and counted."""
        owed, held = self._owed, self._held
        now = tuple(i for i, n in enumerate(owed) if n and not held[i])
        self._held = [i in now for i in range(self._n)]
        self._any_held = bool(now)
        for i in now:
            self.not_sent(i)
        if now:
            self._counters.extra["commands_held"] += len(now)
        return now

    def hold_none(self) -> tuple[int, ...]:
        """On schedule: every motor gets its command (and none was held at this deadline)."""
        if self._any_held:
            self._held, self._any_held = [False] * self._n, False
        return ()

    def on_reply(self, i: int, tau: float, cmd: float) -> bool:
        """Motor i answered, reporting torque ``tau`` against ``cmd`` last commanded (joint side).

        :returns: True when this is the LIMP_REPLIES-th reply in a row that reports less than
            LIMP_RATIO of a command above the floor: the motor is not producing torque.
        """
        self._heard[i] = True
        limp = False
        if abs(cmd) >= self._limp_floor[i] and abs(tau) < LIMP_RATIO * abs(cmd):
            self._limp[i] += 1
            limp = self._limp[i] == LIMP_REPLIES
        else:
            self._limp[i] = 0
        owed = self._owed[i]
        if owed:
            self._owed[i] = owed - 1
            if owed == 1:
                self.n_missing -= 1
        elif self._early[i]:  # ahead: an early answer to this cycle's command, the newest state
            self._early[i] -= 1
        else:  # the answer to a frame whose reply was written off: late, and the newest state
            self._counters.extra["late_replies"] += 1
            if self.unaccounted:
                self.unaccounted -= 1
            extra = self._extra[i]
            if extra:
                self._extra[i] = extra - 1
                if extra == 1:
                    self.n_extra -= 1
        return limp

    def clear_heard(self) -> None:
        """Forget who answered (after a special-frame round: its replies are not a cycle's)."""
        self._heard = [False] * self._n

    def settle(self, overdue: bool) -> int:
        """At a cyclic deadline: how many motors are missing (see module doc), then a new cycle.

        Forgets the written-off replies that did not come; writes off the replies of a motor
        that answered yet owed at LOST_AFTER deadlines in a row (awaited once more), or at once
        if ``overdue`` (the deadline is long after the last command). A motor whose command was
        not sent and that has not answered since is missing too.
        """
        if self.n_extra:
            self._extra, self.n_extra = [0] * self._n, 0
        if not self.n_missing:  # every motor answered its last command (the usual cycle)
            missing = 0
            if self._irregular:
                n = self._n
                self._stale, self._short, self._irregular = [False] * n, [0] * n, False
        else:
            missing = self._write_off(overdue)
        heard = self._heard
        if self._any_unsent:  # a motor whose command never went out has no new state either
            unsent, owed = self._unsent, self._owed
            for i, u in enumerate(unsent):
                unsent[i] = u and not heard[i] and not owed[i]
                missing += unsent[i]
            self._any_unsent = any(unsent)  # until the next begin_commands, for missing()
        for i in range(len(heard)):
            heard[i] = False
        return missing

    def _write_off(self, overdue: bool) -> int:
        """settle's irregular case: some motor owes; returns how many are missing."""
        owed, heard, short, stale = self._owed, self._heard, self._short, self._stale
        missing = 0
        for i, n in enumerate(owed):
            if not n:
                short[i] = 0
                stale[i] = False
                continue
            stale[i] = n > 1 or not heard[i]
            missing += stale[i]
            if not heard[i]:  # silent this cycle (stalled, or dead): whatever it owes may still come
                short[i] = 0
                continue
            short[i] += 1
            if overdue or short[i] >= LOST_AFTER:
                owed[i] = 0
                short[i] = 0
                self.n_missing -= 1
                self._counters.extra["replies_written_off"] += n
                self.unaccounted += n
                if not overdue:  # perhaps late: the next collect waits for them too
                    self._extra[i] = n
                    self.n_extra += 1
        self._irregular = True  # stale flags or short counts to clear at the next clean deadline
        return missing

    def owing(self) -> list[int]:
        """The motors that owe a reply."""
        return [i for i, n in enumerate(self._owed) if n]

    def missing(self) -> list[int]:
        """The motors missing at the last deadline (stale, or their command was not sent)."""
        return [i for i, (stale, unsent) in enumerate(zip(self._stale, self._unsent)) if stale or unsent]
