"""PNG plots of simulation runs: tracking errors, a torque zoom that shows chattering, K(t).

Built on matplotlib's object API with the Agg canvas (no pyplot, no global figure state, no
display), so worker processes and tests can draw concurrently.
"""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from hil.sim import SimResult

#: Torque zoom: this many seconds starting at ZOOM_START_S (after the 5 s disturbance step),
#: or the last ZOOM_LENGTH_S of a shorter run.
ZOOM_START_S = 6.0
ZOOM_LENGTH_S = 0.1


def _figure(n_rows: int, title: str) -> tuple[Figure, list]:
    fig = Figure(figsize=(9.0, 2.3 * n_rows + 0.6), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(n_rows, 1, sharex=True, squeeze=False)[:, 0].tolist()
    fig.suptitle(title)
    return fig, axes


def _save(fig: Figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    return path


def plot_errors(results: Sequence[SimResult], path: str | Path, title: str = "") -> Path:
    """|e_i(t)| per joint on a log axis (steady errors of 1e-4 and transients of 1 rad in one view)."""
    n = max(r.n_joints for r in results)
    fig, axes = _figure(n, title or f"{results[0].scenario}: tracking error")
    for i, ax in enumerate(axes):
        for r in results:
            if i < r.n_joints and r.t.size:
                ax.semilogy(r.t, np.maximum(np.abs(r.e[:, i]), 1e-7), lw=0.8, label=r.label)
        ax.set_ylabel(f"|e{i + 1}| [rad]")
        ax.grid(True, which="both", alpha=0.3)
    axes[-1].set_xlabel("t [s]")
    axes[0].legend(fontsize=7, ncol=4, loc="upper right")
    return _save(fig, Path(path))


def zoom_window(results: Sequence[SimResult]) -> tuple[float, float]:
    end = min(float(r.t[-1]) for r in results if r.t.size) if any(r.t.size for r in results) else 0.0
    start = ZOOM_START_S if end >= ZOOM_START_S + ZOOM_LENGTH_S else max(0.0, end - ZOOM_LENGTH_S)
    return start, start + ZOOM_LENGTH_S


def plot_torque_zoom(results: Sequence[SimResult], path: str | Path, title: str = "") -> Path:
    """τ_i(t) over a short steady window, sample by sample (steps drawn): chattering is visible."""
    n = max(r.n_joints for r in results)
    t0, t1 = zoom_window(results)
    fig, axes = _figure(n, title or f"{results[0].scenario}: torque, {t0:g}-{t1:g} s")
    for i, ax in enumerate(axes):
        for r in results:
            mask = (r.t >= t0) & (r.t <= t1)
            if i < r.n_joints and mask.any():
                ax.step(r.t[mask], r.tau[mask, i], where="post", lw=0.8, label=r.label)
        ax.set_ylabel(f"τ{i + 1} [N·m]")
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel("t [s]")
    axes[0].legend(fontsize=7, ncol=4, loc="upper right")
    return _save(fig, Path(path))


def plot_gain(results: Sequence[SimResult], path: str | Path, title: str = "") -> Path:
    """K_i(t) of every controller that has a switching gain (NaN-only series are skipped)."""
    n = max(r.n_joints for r in results)
    fig, axes = _figure(n, title or f"{results[0].scenario}: switching gain K(t)")
    for i, ax in enumerate(axes):
        for r in results:
            if i < r.n_joints and r.t.size and np.isfinite(r.k[:, i]).any():
                ax.plot(r.t, r.k[:, i], lw=0.9, label=r.label)
        ax.set_ylabel(f"K{i + 1} [N·m]")
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel("t [s]")
    if axes[0].get_legend_handles_labels()[0]:
        axes[0].legend(fontsize=7, ncol=4, loc="upper right")
    return _save(fig, Path(path))


def plot_all(results: Sequence[SimResult], out_dir: str | Path, prefix: str = "") -> list[Path]:
    """errors.png, torque_zoom.png and gain.png (with ``prefix``) in ``out_dir``."""
    out = Path(out_dir)
    return [
        plot_errors(results, out / f"{prefix}errors.png"),
        plot_torque_zoom(results, out / f"{prefix}torque_zoom.png"),
        plot_gain(results, out / f"{prefix}gain.png"),
    ]
