"""ISMC.md's yardstick: tracking, chattering, effort and gain statistics of one run.

Inputs are sampled at the control rate: t (N,), e, u, K (N×n). Per-joint values are lists;
``settle_time`` is one number for the whole arm (NaN if the arm never settles).
"""
from __future__ import annotations

import numpy as np

from controller.errors import ParameterError

METRIC_KEYS = (
    "rms_err_ss", "max_err_ss", "max_err", "settle_time", "tv_per_s", "hf_ratio",
    "u_rms", "u_max", "K_start", "K_max", "K_mean_ss", "K_mean_last",
)
HF_CUTOFF_HZ = 50.0
SETTLE_BAND = 0.05  # of max|e(0)|
LAST_WINDOW_S = 0.5


def _check(t: np.ndarray, e: np.ndarray, u: np.ndarray, K: np.ndarray) -> None:
    if t.ndim != 1 or t.size < 2:
        raise ParameterError(f"t must be 1-D with at least 2 samples, got shape {t.shape}")
    for name, arr in (("e", e), ("u", u), ("K", K)):
        if arr.ndim != 2 or arr.shape[0] != t.size:
            raise ParameterError(f"{name} must have shape ({t.size}, n_joints), got {arr.shape}")
    if not (e.shape[1] == u.shape[1] == K.shape[1]):
        raise ParameterError(f"e, u, K must have the same joint count, got {e.shape[1]}, {u.shape[1]}, {K.shape[1]}")
    if np.any(np.diff(t) <= 0):
        raise ParameterError("t must be strictly increasing")


def settle_time(t: np.ndarray, e: np.ndarray, band: float = SETTLE_BAND) -> float:
    """First time after which max_i |e_i| stays within band·max|e(0)| (NaN if never)."""
    worst = np.max(np.abs(e), axis=1)
    limit = band * worst[0]
    outside = np.nonzero(worst > limit)[0]
    if outside.size == 0:
        return float(t[0])
    last = outside[-1]
    return float(t[last + 1]) if last + 1 < t.size else float("nan")


def hf_ratio(u: np.ndarray, dt: float, cutoff_hz: float = HF_CUTOFF_HZ) -> np.ndarray:
    """Share of the mean-removed power of each column above ``cutoff_hz`` (0 for a constant)."""
    x = u - u.mean(axis=0)
    power = np.abs(np.fft.rfft(x, axis=0)) ** 2
    freq = np.fft.rfftfreq(u.shape[0], dt)
    total = power.sum(axis=0)
    high = power[freq > cutoff_hz].sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(total > 0.0, high / np.where(total > 0.0, total, 1.0), 0.0)


def _mean_or_nan(x: np.ndarray) -> np.ndarray:
    if x.shape[0] == 0:
        return np.full(x.shape[1], np.nan)
    return x.mean(axis=0)


def compute_metrics(t: np.ndarray, e: np.ndarray, u: np.ndarray, K: np.ndarray, steady_after_s: float = 2.0) -> dict[str, object]:
    """All ISMC.md metrics; K may be NaN (controllers without a gain) and stays NaN.

    :raises ParameterError: shapes that do not match, t not increasing.
    """
    t, e, u, K = (np.asarray(a, dtype=float) for a in (t, e, u, K))
    _check(t, e, u, K)
    ss = t > t[0] + steady_after_s
    e_ss, u_ss, K_ss = e[ss], u[ss], K[ss]
    if e_ss.shape[0] >= 2:
        window = float(t[ss][-1] - t[ss][0])
        tv = np.abs(np.diff(u_ss, axis=0)).sum(axis=0) / window
        hf = hf_ratio(u_ss, float(np.median(np.diff(t))))
    else:
        tv = hf = np.full(e.shape[1], np.nan)
    last = t >= t[-1] - LAST_WINDOW_S
    nan = np.full(e.shape[1], np.nan)
    return {
        "rms_err_ss": (np.sqrt(np.mean(e_ss**2, axis=0)) if e_ss.size else nan).tolist(),
        "max_err_ss": (np.max(np.abs(e_ss), axis=0) if e_ss.size else nan).tolist(),
        "max_err": np.max(np.abs(e), axis=0).tolist(),
        "settle_time": settle_time(t, e),
        "tv_per_s": tv.tolist(),
        "hf_ratio": np.asarray(hf).tolist(),
        "u_rms": np.sqrt(np.mean(u**2, axis=0)).tolist(),
        "u_max": np.max(np.abs(u), axis=0).tolist(),
        "K_start": K[0].tolist(),
        "K_max": np.max(K, axis=0).tolist(),
        "K_mean_ss": _mean_or_nan(K_ss).tolist(),
        "K_mean_last": _mean_or_nan(K[last]).tolist(),
    }
