"""The attitude input of the anchored Jacobian: the one recipe every caller uses.

The Jacobian of the anchored filter is evaluated at a causally smoothed attitude, not at the
raw reference: the Jacobian taken at a noisy attitude creates spurious information in the
directions that only real tilts make observable (the errors-in-variables bias of a plug-in
Fisher information), and steady flight is exactly where that matters.  Per sample the recipe
gives five numbers (:data:`ATT_COLUMNS`):

``pitch_s, roll_s``
    End points of least-squares straight lines through the last samples (no lag on ramps), the
    window chosen per sample by the intersection-of-confidence-intervals rule over
    ``M = 2, 4, 8, …`` samples up to the window of ``jacobian_attitude_window_s``: long windows
    while the attitude is steady, short ones in manoeuvres.
``pitch_ref, roll_ref``
    A slow reference of them: exponential average with time constant ``steady_reference_s``
    (per-sample factor ``1 − exp(−Δt/τ)``, so irregular sampling is handled).
``steady``
    1 when both smoothed angles stay within ``steady_tilt_deg`` of the reference: the heading
    offset is then unobservable and the filter projects it out of the Jacobian.

The state of the recipe (a ring of the last samples, running window sums per level — O(levels)
work per sample whatever the rate — their count, the reference) is part of
:class:`~.engine.FilterState`; :func:`attitude_step` advances it by one sample, and
:func:`jacobian_attitude` runs the very same step over a whole log, so batch and streaming
paths get bit-identical inputs.  The window length in samples is fixed from the first positive
sampling interval (causal: nothing later is needed).
"""

from __future__ import annotations

import numpy as np

from ._jit import jit
from .config import FilterConfig

__all__ = [
    "ATT_COLUMNS",
    "attitude_params",
    "attitude_window_samples",
    "attitude_step",
    "n_levels",
    "resize_attitude_ring",
    "jacobian_attitude",
]

#: Columns of the attitude input (N, 5).
ATT_COLUMNS: tuple[str, ...] = ("pitch_s", "roll_s", "pitch_ref", "roll_ref", "steady")


def attitude_window_samples(config: FilterConfig, dt_s: np.ndarray | float) -> int:
    """Ring capacity (samples) of the smoother: the window at the first positive interval."""
    dt = np.atleast_1d(np.asarray(dt_s, float))
    pos = dt[np.isfinite(dt) & (dt > 0)]
    return config.jacobian_attitude_samples(float(pos[0])) if pos.size else 1


def attitude_params(config: FilterConfig) -> np.ndarray:
    """Parameters of :func:`attitude_step`: ``[noise_rad, tau_s, steady_threshold_rad]``."""
    thr = np.radians(config.steady_tilt_deg) if config.steady_tilt_deg > 0 else -1.0
    return np.array([np.radians(config.attitude_noise_deg), config.steady_reference_s, thr])


@jit
def n_levels(cap: int) -> int:
    """Window levels of the smoother for a ring of ``cap`` samples: ``M = 2, 4, …`` up to
    ``cap`` and, last, ``cap`` itself (the fixed window of the noise-free rule)."""
    k = 0
    m = 2
    while m <= cap:
        k += 1
        m *= 2
    return k + 1


@jit
def _level_size(level: int, n_lv: int, cap: int) -> int:
    return cap if level == n_lv - 1 else 2 << level


@jit
def _slide(buf: np.ndarray, sums: np.ndarray, count: int, y0: float, y1: float,
           gone0: float, gone1: float) -> None:
    """Add the newest sample (``count`` already includes it) to every level's window sums.

    ``sums[c, level, 0]`` = Σ y and ``sums[c, level, 1]`` = Σ j·y (j = 0 for the oldest sample
    of the window) over the last ``min(M, count)`` samples of column c.  A full window slides:
    ``Σjy' = Σjy − (Σy − y_old) + (M − 1) y_new``.  O(levels) per sample instead of O(M).
    ``gone0, gone1``: the samples the newest one overwrote in the ring (the oldest of a window
    as long as the ring).
    """
    cap = buf.shape[0]
    n_lv = sums.shape[1]
    last = (count - 1) % cap
    for lv in range(n_lv):
        m = _level_size(lv, n_lv, cap)
        for c in range(2):
            y = y0 if c == 0 else y1
            if count <= m:
                sums[c, lv, 0] += y
                sums[c, lv, 1] += (count - 1) * y
            else:
                if m < cap:
                    old = buf[(last - m + cap) % cap, c]
                else:
                    old = gone0 if c == 0 else gone1
                sy = sums[c, lv, 0]
                sums[c, lv, 1] += -(sy - old) + (m - 1) * y
                sums[c, lv, 0] = sy - old + y


@jit
def _line_end_sums(sy: float, sjy: float, m: int, last_value: float) -> float:
    """End point of the least-squares line through m samples with sums Σy, Σjy."""
    if m <= 1:
        return last_value
    s1 = m * (m - 1) / 2.0
    s2 = (m - 1) * m * (2 * m - 1) / 6.0
    slope = (m * sjy - s1 * sy) / (m * s2 - s1 * s1)
    return (sy - slope * s1) / m + slope * (m - 1)


@jit
def _ici_end(buf: np.ndarray, sums: np.ndarray, col: int, last: int, avail: int,
             noise: float) -> float:
    """Adaptive end-point estimate (intersection of confidence intervals, Γ = 2)."""
    cap = buf.shape[0]
    n_lv = sums.shape[1]
    if noise <= 0.0 or cap <= 2:
        lv = n_lv - 1
        return _line_end_sums(sums[col, lv, 0], sums[col, lv, 1], min(cap, avail),
                              buf[last, col])
    lo = -np.inf
    hi = np.inf
    chosen = buf[last, col]
    for lv in range(n_lv - 1):
        m = 2 << lv
        mm = min(m, avail)
        est = _line_end_sums(sums[col, lv, 0], sums[col, lv, 1], mm, buf[last, col])
        sig = noise * np.sqrt((4.0 * mm - 2.0) / (mm * (mm + 1.0)))
        lo = max(lo, est - 2.0 * sig)
        hi = min(hi, est + 2.0 * sig)
        if lo > hi:
            break
        chosen = est
    return chosen


@jit
def attitude_step(
    buf: np.ndarray,
    sums: np.ndarray,
    count: int,
    ref: np.ndarray,
    pitch: float,
    roll: float,
    dt: float,
    params: np.ndarray,
    out: np.ndarray,
) -> int:
    """Advance the smoother by one sample; writes the 5 attitude inputs into ``out``.

    Parameters
    ----------
    buf : ndarray (M, 2)
        Ring of the last pitch and roll samples, rad (updated).
    sums : ndarray (2, L, 2)
        Window sums per column and level (:func:`n_levels`; updated).
    count : int
        Samples seen so far.
    ref : ndarray (2,)
        Slow reference (updated).
    pitch, roll : float
        This sample's attitude reference, rad.
    dt : float
        Interval since the previous sample, s.
    params : ndarray (3,)
        From :func:`attitude_params`.
    out : ndarray (5,)
        Receives :data:`ATT_COLUMNS`.

    Returns
    -------
    int
        The new count.
    """
    cap = buf.shape[0]
    last = count % cap
    gone0 = buf[last, 0]
    gone1 = buf[last, 1]
    buf[last, 0] = pitch
    buf[last, 1] = roll
    count += 1
    _slide(buf, sums, count, pitch, roll, gone0, gone1)
    avail = min(count, cap)
    noise = params[0]
    tau = params[1]
    thr = params[2]
    s0 = _ici_end(buf, sums, 0, last, avail, noise)
    s1 = _ici_end(buf, sums, 1, last, avail, noise)
    if count == 1:
        ref[0] = s0
        ref[1] = s1
    elif dt > 0.0:
        alpha = 1.0 - np.exp(-dt / tau) if tau > 0.0 else 1.0
        ref[0] = alpha * s0 + (1.0 - alpha) * ref[0]
        ref[1] = alpha * s1 + (1.0 - alpha) * ref[1]
    out[0] = s0
    out[1] = s1
    out[2] = ref[0]
    out[3] = ref[1]
    steady = thr > 0.0 and abs(s0 - ref[0]) < thr and abs(s1 - ref[1]) < thr
    out[4] = 1.0 if steady else 0.0
    return count


@jit
def _attitude_series(pitch: np.ndarray, roll: np.ndarray, dt: np.ndarray, cap: int,
                     params: np.ndarray, out: np.ndarray) -> None:
    buf = np.zeros((cap, 2))
    sums = np.zeros((2, n_levels(cap), 2))
    ref = np.zeros(2)
    count = 0
    for k in range(pitch.shape[0]):
        count = attitude_step(buf, sums, count, ref, pitch[k], roll[k], dt[k], params, out[k])


def jacobian_attitude(
    pitch_rad: np.ndarray, roll_rad: np.ndarray, dt_s: np.ndarray, config: FilterConfig
) -> np.ndarray:
    """Attitude inputs of the Jacobian over a whole log, shape (N, 5) (:data:`ATT_COLUMNS`).

    Exactly what the engine computes sample by sample (:func:`attitude_step` from an empty
    ring).  ``dt_s`` (N,) are the sampling intervals (row 0 unused).
    """
    pitch = np.ascontiguousarray(pitch_rad, dtype=float)
    roll = np.ascontiguousarray(roll_rad, dtype=float)
    dt = np.ascontiguousarray(dt_s, dtype=float)
    if not (pitch.shape == roll.shape == dt.shape):
        raise ValueError(f"pitch, roll and dt must have one shape, got {pitch.shape}, "
                         f"{roll.shape}, {dt.shape}")
    out = np.zeros((pitch.shape[0], 5))
    _attitude_series(pitch, roll, dt, attitude_window_samples(config, dt),
                     attitude_params(config), out)
    return out


def resize_attitude_ring(buf: np.ndarray, count: int,
                         cap: int) -> tuple[np.ndarray, np.ndarray, int]:
    """A ring of ``cap`` samples holding the last samples of ``buf`` (``count`` seen so far).

    Returns the new ring, its window sums and the number of samples it holds (the new count).
    """
    old_cap = buf.shape[0]
    kept = min(count, old_cap, cap)
    new = np.zeros((cap, 2))
    sums = np.zeros((2, n_levels(cap), 2))
    for j in range(kept):
        src = buf[(count - kept + j) % old_cap]
        new[j % cap] = src
        _slide(new, sums, j + 1, float(src[0]), float(src[1]), 0.0, 0.0)
    return new, sums, kept
