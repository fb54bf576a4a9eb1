"""The loop's clock: absolute deadlines, the hybrid wait's spin from the config, lockstep time."""
from __future__ import annotations

import time
from pathlib import Path

import pytest

from hil.config import load_config
from hil.errors import ConfigError
from hil.pacing import DEFAULT_SPIN_NS, LockstepPacer, RealtimePacer, make_pacer
from tests.conftest import CONFIGS
from tests.test_config import BASE, write


@pytest.mark.parametrize("spin_ns", [0, 60_000, 10_000_000])
def test_a_wait_never_returns_before_its_deadline_and_the_schedule_stays_absolute(spin_ns: int) -> None:
    pacer = RealtimePacer(0.002, spin_ns=spin_ns)
    assert pacer.spin_ns == min(spin_ns, 1_000_000)  # at most half the period is spun
    pacer.start()
    for k in (0, 1, 2, 5):
        late = pacer.wait(k)
        woke = time.monotonic_ns()
        assert late >= 0 and woke >= pacer.deadline_ns(k)
        assert pacer.deadline_ns(k) - pacer.deadline_ns(0) == k * 2_000_000  # skipped slots do not shift it


def test_make_pacer_takes_the_spin_and_lockstep_has_none() -> None:
    assert make_pacer("realtime", 1e-3).spin_ns == DEFAULT_SPIN_NS
    assert make_pacer("realtime", 1e-3, spin_ns=25_000).spin_ns == 25_000
    lockstep = make_pacer("lockstep", 1e-3, spin_ns=25_000)
    assert isinstance(lockstep, LockstepPacer) and lockstep.wait(7) == 0


def test_the_config_sets_the_wake_spin(tmp_path: Path) -> None:
    assert load_config(CONFIGS / "arm3dof.toml").controller.wake_spin_us == DEFAULT_SPIN_NS / 1000
    text = BASE.replace('io_schedule = "overlapped"', 'io_schedule = "overlapped"\nwake_spin_us = 150', 1)
    assert load_config(write(tmp_path, text)).controller.wake_spin_us == 150.0
    bad = BASE.replace('io_schedule = "overlapped"', 'io_schedule = "overlapped"\nwake_spin_us = -5', 1)
    with pytest.raises(ConfigError, match=r"controller\.wake_spin_us: .*>= 0"):
        load_config(write(tmp_path, bad))
