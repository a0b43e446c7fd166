"""Pitch and roll rates of the lag/delay term: shrunk where they are noise, and followed by
the sensor's first-order response.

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

Response (:func:`lag_response_step`).  The lag term ``−τ Ċ u`` is the first-order expansion of
a sensor that follows the field with time constant ``τ``; it holds while the rates change slowly
over ``τ``.  At a roll-in the roll rate jumps within one sample, and the sensor's lag builds up
over ``τ``, not at once: the expansion is then off by ``τ Δφ̇ |B|`` (≈ 870 nT for 10 °/s, 0.1 s,
50 µT) decaying with ``τ``.  The exact response of the lag angle ``e`` (``ė = ω − e/τ``) to
a rate constant over each interval is ``e_k = a e_{k−1} + τ (1 − a) ω_k``, ``a = exp(−Δt/τ)``,
so the term uses the effective rate ``e_k / τ``: the rates through a first-order filter with the
lag state's own time constant.  A delay shorter than a sample needs no such filter (its lag
angle is ``d ω_k``), and the one state carries both: ``FilterConfig.lag_response_share`` is the
share of it taken as the time constant (SPEC §2 puts a fluxgate's time constant at 0.1–0.5 s
and a bus delay at tens of ms, so ≥ 70 % of the sum; 0.75 by default, measured in
:class:`~.config.FilterConfig`).  The exact recursion needs the rates of the sample's own
interval (``lag_rate_delay_samples = 0``); with those of the interval before it is one sample
late.  Measured on a simulated 10 Hz flight with only a 0.1 s sensor lag
(perfect attitude, no map): the residual of the true state in the S-turns, per axis, is 35–49 nT
rms with the rates of the interval before, 27–38 nT with the sample's own, and 10–14 nT
through the response (white noise 10 nT); the filter's cruise heading bias on that flight went
from −0.20° (interval before, no response) to −0.08° (own interval, share 0.75).  The
heading rate is not passed through it: it changes smoothly with the bank angle (the
second-order term is a few nT), and it is also the process input.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np

from ._jit import jit
from .models import jit_kernel

if TYPE_CHECKING:
    from .config import FilterConfig
    from .inputs import FilterInputs

__all__ = ["RATE_NOISE_COLS", "new_rate_noise_state", "new_lag_response_state",
           "lag_response_step", "shrink_for", "shrink_rates", "shrunk_inputs"]

#: Columns of the per-axis state: last rate (rad/s), mean |Δr| (rad/s), samples seen.
RATE_NOISE_COLS = 3
#: E|Δr| = √(2/π) · √3 · σ_r for white attitude noise.
_ABS_TO_SIGMA = 1.0 / (math.sqrt(2.0 / math.pi) * math.sqrt(3.0))


def new_rate_noise_state() -> np.ndarray:
    """Fresh state for :func:`shrink_rates`: ndarray (2, 3), rows pitch and roll."""
    return np.zeros((2, RATE_NOISE_COLS))


def new_lag_response_state() -> np.ndarray:
    """Fresh lag-term state of the engine: ndarray (2, 2), pitch and roll columns, rad/s.

    Row 0: the state of :func:`lag_response_step`; row 1: the last row's pitch and roll rates
    (the shift of ``FilterConfig.lag_rate_delay_samples = 1``, :func:`shrink_for`).
    """
    return np.zeros((2, 2))


@jit_kernel
def lag_response_step(state: np.ndarray, rates: np.ndarray, dt: float, tau_s: float,
                      share: float) -> None:  # pragma: no cover - compiled
    """Pass one sample's pitch and roll rates through the sensor's first-order response.

    The lag/delay state ``τ`` is split into a time constant ``share · τ`` and a delay
    ``(1 − share) · τ``.  For rates constant over each interval and a delay shorter than it,
    the lag angle is ``(1 − share) τ ω_k + share τ ē_k`` with ``ē`` the rates through the
    first-order filter of time constant ``share · τ``; the effective rate is that angle over
    ``τ``.

    Parameters
    ----------
    state : ndarray (2,)
        Filtered pitch and roll rates ``ē`` so far, rad/s (updated in place).
    rates : ndarray (3,)
        Heading, pitch and roll rates of the interval ending at this sample, rad/s; the pitch
        and roll entries are replaced by the effective rates (the heading rate is left alone).
    dt : float
        Interval, s (0: no time passes, the state holds).
    tau_s : float
        The lag/delay state, s; ``<= 0`` passes the rates unchanged.
    share : float
        Share of ``τ`` that is the sensor's time constant, in [0, 1] (0: a pure delay, the
        rates pass unchanged).
    """
    tc = share * tau_s
    if tc > 0.0:
        a = math.exp(-dt / tc) if dt > 0.0 else 1.0
    else:
        a = 0.0
    for j in range(2):
        r = rates[j + 1]
        if math.isfinite(r):
            state[j] = a * state[j] + (1.0 - a) * r
            if tc > 0.0:
                rates[j + 1] = share * state[j] + (1.0 - share) * r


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
               state: np.ndarray, last: np.ndarray | None = None) -> np.ndarray:
    """The rates the engine's lag term uses under ``config`` (states updated in place).

    With ``lag_rate_delay_samples = 1`` the pitch and roll rates are first shifted by one row
    (each row takes the rates of the interval before its own; ``last`` (2,) holds the last
    row's rates across calls, zeros at the start), then shrunk (:func:`shrink_rates`, with
    ``config``'s σ count and time constant).  The rates unchanged when the configuration has no
    lag state, or neither shift nor shrinkage.
    """
    if not config.lag_on:
        return rates
    src = rates
    if config.lag_rate_delay_samples > 0 and len(rates):
        prev = np.zeros(2) if last is None else last
        src = np.array(rates, dtype=float, copy=True)
        src[1:, 1:] = rates[:-1, 1:]
        src[0, 1:] = prev
        prev[:] = rates[-1, 1:]
    if config.lag_rate_shrink_sigmas <= 0:
        return src
    out = np.empty((len(src), 3))
    shrink_rates(np.ascontiguousarray(src, dtype=float), np.ascontiguousarray(dt, dtype=float),
                 state, float(config.lag_rate_shrink_sigmas),
                 float(config.lag_rate_noise_tau_s), out)
    return out


def shrunk_inputs(inputs: FilterInputs, config: FilterConfig) -> FilterInputs:
    """``inputs`` with the lag term's rates shrunk (and shifted by ``lag_rate_delay_samples``)
    over the whole log, as the engine does.

    The shrinkage and the shift are causal and depend on the rates and intervals only, so this
    equals what the engine's forward filter applies sample by sample; for callers that run the
    samples in another order (the smoother's backward re-runs), which then use the rates as
    given (``lag_rate_shrink_sigmas = 0``, ``lag_rate_delay_samples = 0``).  The response
    (``lag_response_share``) depends on the lag state and is not applied here.
    """
    out = shrink_for(config, inputs.rates_rad_s, inputs.dt_s, new_rate_noise_state(),
                     np.zeros(2))
    return inputs if out is inputs.rates_rad_s else replace(inputs, rates_rad_s=out)
