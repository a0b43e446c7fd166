"""Pitch and roll rates of the lag/delay term, shrunk towards zero where they are noise.

The lag/delay state multiplies the body-frame rate of change of the field, which needs the
pitch and roll rates; the inputs carry them as differences of the logged attitude (of the
interval before each sample, see :func:`~.inputs.prepare_inputs`).  A white attitude error σ
gives such a difference an error of √2 σ / Δt on every sample, in straight flight too, where
the true rate is zero.  A fit of the lag on that regressor is attenuated towards zero (errors in
variables): every noisy straight-flight sample looks like evidence of "no lag".  Measured on the
``textbook`` flight with a 100 ms delay: the state read 84 ms after the manoeuvres and 42 ms
at the end of the cruise with 0.05° of attitude noise (4 ms with 0.1°), and 97 ms throughout
with the true rates.

The remedy is regression calibration: use the expected true rate given the noisy one.  Rates
are mostly zero with occasional manoeuvres, for which the positive-part shrinkage
``r · max(0, 1 − (c σ_r / r)²)`` is a good approximation of that expectation: a rate within
``c σ_r`` of zero is treated as noise (set to 0), a clear manoeuvre passes almost unchanged.
``σ_r`` is measured causally, per axis, from the data: for white attitude noise the change of
the rate between consecutive samples has variance ``3 σ_r²``, and a manoeuvre's roll-in is a
rare outlier, so a clipped exponential mean of ``|Δr|`` (time constant ``tau_s``) estimates it.
With this the same flight reads 99–100 ms from the manoeuvres to the end (``c = 3``).

The state of the estimate (per axis: last rate, mean ``|Δr|``, samples seen) is part of the
filter state, so a batch run, a resumed run and the live loop agree sample by sample.
Written by hand: it is a few scalar operations per sample inside the engine.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np

from ._jit import jit

if TYPE_CHECKING:
    from .config import FilterConfig
    from .inputs import FilterInputs

__all__ = ["RATE_NOISE_COLS", "new_rate_noise_state", "shrink_for", "shrink_rates",
           "shrunk_inputs"]

#: Columns of the per-axis state: last rate (rad/s), mean |Δr| (rad/s), samples seen.
RATE_NOISE_COLS = 3
#: E|Δr| = √(2/π) · √3 · σ_r for white attitude noise.
_ABS_TO_SIGMA = 1.0 / (math.sqrt(2.0 / math.pi) * math.sqrt(3.0))


def new_rate_noise_state() -> np.ndarray:
    """Fresh state for :func:`shrink_rates`: ndarray (2, 3), rows pitch and roll."""
    return np.zeros((2, RATE_NOISE_COLS))


@jit
def shrink_rates(rates: np.ndarray, dt: np.ndarray, state: np.ndarray, n_sigma: float,
                 tau_s: float, out: np.ndarray) -> None:  # pragma: no cover - compiled
    """Shrink the pitch and roll rates towards zero by their measured noise (causal).

    Parameters
    ----------
    rates : ndarray (N, 3)
        Heading, pitch and roll rates, rad/s (column 0 is copied unchanged).
    dt : ndarray (N,)
        Interval before each sample, s.
    state : ndarray (2, 3)
        Per-axis state (see :data:`RATE_NOISE_COLS`), updated in place.
    n_sigma : float
        ``c``: rates within ``c σ_r`` of zero are treated as noise; 0 copies the rates.
    tau_s : float
        Time constant of the noise estimate, s.
    out : ndarray (N, 3)
        The shrunk rates, rad/s.
    """
    N = rates.shape[0]
    for k in range(N):
        out[k, 0] = rates[k, 0]
        for a in range(2):
            r = rates[k, a + 1]
            if n_sigma <= 0.0 or not math.isfinite(r):
                out[k, a + 1] = r
                continue
            seen = state[a, 2]
            if seen >= 1.0:
                d = abs(r - state[a, 0])
                h = dt[k]
                alpha = 1.0 / (seen + 1.0)
                if h > 0.0 and tau_s > 0.0:
                    alpha = max(alpha, min(1.0, h / tau_s))
                if seen >= 2.0 and state[a, 1] > 0.0:  # clip roll-ins (outliers of the noise)
                    d = min(d, 4.0 * state[a, 1])
                state[a, 1] += alpha * (d - state[a, 1])
            state[a, 0] = r
            state[a, 2] = seen + 1.0
            sig = state[a, 1] * _ABS_TO_SIGMA
            if state[a, 2] < 3.0:
                out[k, a + 1] = 0.0  # no noise estimate yet: no lag term
            elif r * r > 0.0:
                out[k, a + 1] = r * max(0.0, 1.0 - (n_sigma * sig) ** 2 / (r * r))
            else:
                out[k, a + 1] = 0.0


def shrink_for(config: FilterConfig, rates: np.ndarray, dt: np.ndarray,
               state: np.ndarray) -> np.ndarray:
    """The rates the engine's lag term uses under ``config`` (``state`` updated in place).

    The rates unchanged when the configuration has no lag state or no shrinkage; else a new
    (N, 3) array from :func:`shrink_rates` with ``config``'s σ count and time constant.
    """
    if not (config.lag_on and config.lag_rate_shrink_sigmas > 0):
        return rates
    out = np.empty((len(rates), 3))
    shrink_rates(np.ascontiguousarray(rates, dtype=float), np.ascontiguousarray(dt, dtype=float),
                 state, float(config.lag_rate_shrink_sigmas),
                 float(config.lag_rate_noise_tau_s), out)
    return out


def shrunk_inputs(inputs: FilterInputs, config: FilterConfig) -> FilterInputs:
    """``inputs`` with the lag term's rates shrunk over the whole log, as the engine does.

    The shrinkage is causal and depends on the rates and intervals only, so this equals what
    the engine's forward filter applies sample by sample; for callers that run the samples in
    another order (the smoother's backward re-runs), which then use the rates as given
    (``lag_rate_shrink_sigmas = 0``).
    """
    out = shrink_for(config, inputs.rates_rad_s, inputs.dt_s, new_rate_noise_state())
    return inputs if out is inputs.rates_rad_s else replace(inputs, rates_rad_s=out)
