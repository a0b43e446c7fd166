"""The filter engine: one evolving state, one step, one run — every path drives it.

Batch estimates, streaming, checkpoint/resume, the switching channels and change detectors, the
smoother's forward pass, robust segments and Monte Carlo all advance a :class:`FilterState`
through :class:`Engine`; none of them drives the Kalman core itself.  Three things are kept
apart (as VQF does):

* tuning — :class:`~.config.FilterConfig` (frozen, validated);
* coefficients derived from it — held by :class:`Engine` (random-walk intensities, gate,
  noise variances, attitude-smoother parameters);
* everything that evolves — :class:`FilterState`: estimate, covariance, linearization anchor,
  mode, counters (including the run of gated updates that triggers recovery), the attitude
  smoother of the Jacobian, and, while the anchored filter is in its start window, that window's
  samples.  It saves to a JSON-ready dictionary and restores exactly.

Policies (gating recovery, forced updates, anchoring, the steady-flight projection) are in one
place: the compiled :func:`~.stepper.run_steps` and :meth:`Engine._anchor` (the start-window
fit of :mod:`.start`).  A run split into blocks anywhere — one sample at a time, checkpoint
chunks, robust segments — gives the same numbers as one block.

Causality: the output for sample ``k`` depends on samples ``0 … k`` only.  Inside its start
window the anchored filter refits the window so far at ``FilterConfig.window_fit_times_s``
(the rows before the first refit are anchored at the prior) and continues anchored at each
fit; every fit replaces the state *after* its last sample, never the rows already produced.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .attitude import attitude_params, resize_attitude_ring
from .config import FilterConfig, FilterKind
from .inputs import FilterInputs
from .kalman import (
    MODE_ANCHORED,
    MODE_COVARIANCE,
    MODE_EKF,
    MODE_FIRST_ESTIMATE,
    WS_H_NU,
    is_anchored,
    make_workspace,
)
from .layout import StateLayout
from .loadstep import LS_STEPS, N_LS_META, load_step_columns, new_load_step_state
from .rates import new_lag_response_state, new_rate_noise_state, shrink_for
from .start import fit_start_window, initial_state
from .stepper import (
    CTR_ATT,
    CTR_GATED,
    CTR_GATED_RUN,
    CTR_MISSING,
    CTR_STEPS,
    N_COUNTERS,
    run_steps,
)

__all__ = [
    "Mode",
    "Sample",
    "UpdateInfo",
    "FilterState",
    "RunOutput",
    "Engine",
]

# window rows: z(3) pitch roll att(5) rates(3) dt inc(3)
_W_Z, _W_PITCH, _W_ROLL, _W_ATT, _W_RATES, _W_DT, _W_INC = (
    slice(0, 3), 3, 4, slice(5, 10), slice(10, 13), 13, slice(14, 17))
_W_COLS = 17


class Mode:
    """Linearization modes of the engine (values of :attr:`FilterState.mode`)."""

    EKF = MODE_EKF
    ANCHORED = MODE_ANCHORED
    COVARIANCE = MODE_COVARIANCE
    FIRST_ESTIMATE = MODE_FIRST_ESTIMATE  # anchored after the start window (kalman.linearize)


@dataclass(frozen=True)
class Sample:
    """One sample of the filter's inputs (as :class:`~.inputs.FilterInputs` holds them).

    Attributes
    ----------
    mag_nT : ndarray (3,)
        Magnetometer, body axes, nT (NaN: prediction only).
    pitch_rad, roll_rad : float
        Attitude reference, rad.
    rates_rad_s : ndarray (3,)
        Heading-rate input and pitch, roll rates over the interval ending here, rad/s.
    dt_s : float
        Interval since the previous sample, s (0 for the first).
    increments : ndarray (3,)
        Known increments of heading (−ΔD, rad), inclination (rad) and field (nT).
    extra_var_nT2 : float
        Extra measurement variance on every axis for this sample, nT².
    skip_update : bool
        Predict only.
    """

    mag_nT: np.ndarray
    pitch_rad: float
    roll_rad: float
    rates_rad_s: np.ndarray
    dt_s: float
    increments: np.ndarray = field(default_factory=lambda: np.zeros(3))
    extra_var_nT2: float = 0.0
    skip_update: bool = False

    @classmethod
    def from_inputs(cls, inputs: FilterInputs, k: int, extra_var_nT2: float = 0.0,
                    skip_update: bool = False) -> Sample:
        """Sample ``k`` of ``inputs``."""
        return cls(inputs.mag_nT[k], float(inputs.pitch_rad[k]), float(inputs.roll_rad[k]),
                   inputs.rates_rad_s[k], float(inputs.dt_s[k]), inputs.increments[k],
                   float(extra_var_nT2), bool(skip_update))


@dataclass(frozen=True)
class UpdateInfo:
    """What one update computed (the record of the Kalman core; arrays are copies).

    ``used`` is False when no measurement reached the update (NaN, skipped): the other fields
    are then NaN / None.  ``innovation_nT``, ``H``, ``S`` (its lower Cholesky factor
    ``S_chol``) and ``PHt = P⁻Hᵀ`` are those of the update, taken or gated; ``gain`` is set only
    when the update was taken.  ``loglik = −½(νᵀS⁻¹ν + log det S + 3 log 2π)``.  ``x`` and
    ``sigma`` are the sample's output row (the estimate after its update; at the last sample of
    the start window the state then continues from the window fit, which is not this row).
    """

    used: bool
    gated: bool
    nis: float
    loglik: float
    att_jac: np.ndarray
    x: np.ndarray
    sigma: np.ndarray
    innovation_nT: np.ndarray | None = None
    H: np.ndarray | None = None
    S: np.ndarray | None = None
    S_chol: np.ndarray | None = None
    PHt: np.ndarray | None = None
    gain: np.ndarray | None = None


def _append_window(st: FilterState, rows: np.ndarray) -> None:
    """Append start-window rows, doubling the buffer when full (amortized O(1) per row even
    when a streaming caller adds one row at a time)."""
    assert st.window is not None
    need = st.window_rows + rows.shape[0]
    if need > st.window.shape[0]:
        grown = np.empty((max(need, 2 * st.window.shape[0], 64), _W_COLS))
        grown[: st.window_rows] = st.window[: st.window_rows]
        st.window = grown
    st.window[st.window_rows: need] = rows
    st.window_rows = need


def _noise_state(saved: np.ndarray | None) -> np.ndarray:
    """The adaptive-noise state (5, 3) from a saved one (states saved before the inflation
    for correlated innovations hold only the two variance rows: its statistics start afresh)."""
    out = np.r_[np.ones((2, 3)), np.zeros((2, 3)), np.ones((1, 3))]
    if saved is not None:
        a = np.asarray(saved, float).reshape(-1, 3)
        out[: a.shape[0]] = a[:5]
    return out


def _load_step_state(buf: np.ndarray | None, meta: np.ndarray | None,
                     n: int) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The step test's saved state, or None (start afresh) when it was saved in another
    layout (states saved before the test, or by an earlier version of it)."""
    cols = load_step_columns(n)
    if buf is None or meta is None or buf.size % cols or meta.size != N_LS_META:
        return None, None
    return buf.reshape(-1, cols), meta


def _to_list(a: np.ndarray | None) -> Any:
    return None if a is None else np.asarray(a).tolist()


@dataclass
class FilterState:
    """Everything of a filter that evolves (see the module docstring).

    Attributes
    ----------
    x, P, x_lin : ndarray (n,), (n, n), (n,)
        Estimate, covariance, linearization anchor.
    mode : int
        :class:`Mode` value.
    counters : ndarray (5,) int64
        Gated run, steps, gated total, samples without measurement, attitude samples (the
        ``CTR_*`` positions of :mod:`.stepper`).
    att_buf, att_sums, att_ref : ndarray (M, 2), (2, L, 2), (2,)
        Attitude smoother of the Jacobian: ring, window sums per level, slow reference
        (``M = 1`` until the first positive interval).
    att_sized : bool
        The ring has its final size.
    elapsed_s : float
        Time since the first sample (start-window bookkeeping).
    window : ndarray (capacity, 17) or None
        Start-window samples while the anchored filter collects them (the first
        ``window_rows`` rows are used; the buffer grows by doubling), else None.
    prior_x, prior_P : ndarray or None
        Prior at the first sample (needed by the start-window fit), else None.
    noise_ab : ndarray (5, 3)
        Posterior (α, β) of the per-axis magnetometer noise variance (β/α, nT²), and the
        statistics of correlated innovations with their inflation factor (rows 2–4, see
        :func:`~.stepper.correlation_inflation`).
    window_guess : ndarray (n,) or None
        The last refit's state at the window's first sample (start point of the next fit).
    rate_noise : ndarray (2, 3)
        Noise estimate of the pitch and roll rates of the lag term (:mod:`.rates`).
    lag_response : ndarray (2, 2)
        The lag term's pitch and roll rates as the sensor's first-order response has followed
        them (row 0), and those of the last interval (row 1), rad/s
        (:func:`~.rates.new_lag_response_state`).
    load_buf, load_meta : ndarray (L, 3n + 16), (10,)
        The test for steps of the permanent field (:mod:`.loadstep`): its candidates (``L = 1``
        until the first positive interval sizes the window) and its counters.
    """

    x: np.ndarray
    P: np.ndarray
    x_lin: np.ndarray
    mode: int = MODE_EKF
    counters: np.ndarray = field(default_factory=lambda: np.zeros(N_COUNTERS, np.int64))
    att_buf: np.ndarray = field(default_factory=lambda: np.zeros((1, 2)))
    att_ref: np.ndarray = field(default_factory=lambda: np.zeros(2))
    att_sized: bool = False
    elapsed_s: float = 0.0
    window: np.ndarray | None = None
    prior_x: np.ndarray | None = None
    prior_P: np.ndarray | None = None
    att_sums: np.ndarray = field(default_factory=lambda: np.zeros((2, 1, 2)))
    noise_ab: np.ndarray = field(default_factory=lambda: _noise_state(None))
    window_rows: int = 0
    window_guess: np.ndarray | None = None
    rate_noise: np.ndarray = field(default_factory=new_rate_noise_state)
    lag_response: np.ndarray = field(default_factory=new_lag_response_state)
    load_buf: np.ndarray | None = None
    load_meta: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.load_buf is None or self.load_meta is None:
            self.load_buf, self.load_meta = new_load_step_state(self.x.shape[0])

    @property
    def n_load_steps(self) -> int:
        """Steps of the permanent field declared (:mod:`.loadstep`)."""
        assert self.load_meta is not None
        return int(self.load_meta[LS_STEPS])

    @property
    def n_steps(self) -> int:
        return int(self.counters[CTR_STEPS])

    @property
    def n_gated(self) -> int:
        """Usable measurements rejected by the gate."""
        return int(self.counters[CTR_GATED])

    @property
    def n_missing(self) -> int:
        """Samples without a usable measurement."""
        return int(self.counters[CTR_MISSING])

    @property
    def gated_run(self) -> int:
        return int(self.counters[CTR_GATED_RUN])

    @property
    def in_start_window(self) -> bool:
        return self.window is not None

    @property
    def window_data(self) -> np.ndarray | None:
        """The start-window samples collected so far, (rows, 17), or None."""
        return None if self.window is None else self.window[: self.window_rows]

    @property
    def sigma(self) -> np.ndarray:
        return np.sqrt(np.maximum(np.diag(self.P), 0.0))

    @property
    def mag_noise_nT(self) -> np.ndarray:
        """Current magnetometer noise σ per axis (adaptive filters), nT, including the
        inflation for time-correlated innovations (1 when off)."""
        return np.sqrt(self.noise_ab[1] / self.noise_ab[0] * self.noise_ab[4])

    def copy(self) -> FilterState:
        return FilterState(
            self.x.copy(), self.P.copy(), self.x_lin.copy(), int(self.mode),
            self.counters.copy(), self.att_buf.copy(), self.att_ref.copy(), self.att_sized,
            float(self.elapsed_s),
            None if self.window is None else self.window[: self.window_rows].copy(),
            None if self.prior_x is None else self.prior_x.copy(),
            None if self.prior_P is None else self.prior_P.copy(), self.att_sums.copy(),
            self.noise_ab.copy(), int(self.window_rows),
            None if self.window_guess is None else self.window_guess.copy(),
            self.rate_noise.copy(), self.lag_response.copy(),
            None if self.load_buf is None else self.load_buf.copy(),
            None if self.load_meta is None else self.load_meta.copy())

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dictionary (floats written with full precision by ``json``)."""
        return {
            "x": _to_list(self.x), "P": _to_list(self.P), "x_lin": _to_list(self.x_lin),
            "mode": int(self.mode), "counters": [int(c) for c in self.counters],
            "att_buf": _to_list(self.att_buf), "att_ref": _to_list(self.att_ref),
            "att_sized": bool(self.att_sized), "elapsed_s": float(self.elapsed_s),
            "window": _to_list(self.window_data), "prior_x": _to_list(self.prior_x),
            "prior_P": _to_list(self.prior_P), "att_sums": _to_list(self.att_sums),
            "window_guess": _to_list(self.window_guess),
            "noise_ab": _to_list(self.noise_ab), "rate_noise": _to_list(self.rate_noise),
            "lag_response": _to_list(self.lag_response),
            "load_buf": _to_list(self.load_buf), "load_meta": _to_list(self.load_meta),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FilterState:
        def arr(key: str) -> np.ndarray | None:
            v = d.get(key)
            return None if v is None else np.asarray(v, float)

        try:
            x, P, x_lin = arr("x"), arr("P"), arr("x_lin")
            assert x is not None and P is not None and x_lin is not None
            window = arr("window")
            if window is not None:
                window = window.reshape(-1, _W_COLS)
            buf = arr("att_buf")
            ref = arr("att_ref")
            sums = arr("att_sums")
            nab = arr("noise_ab")
            rn = arr("rate_noise")  # absent from states saved before the rate shrinkage
            lr = arr("lag_response")  # absent from states saved before the lag response
            lb, lm = arr("load_buf"), arr("load_meta")  # absent before the step test
            return cls(x, P, x_lin, int(d["mode"]), np.asarray(d["counters"], np.int64),
                       np.zeros((1, 2)) if buf is None else buf.reshape(-1, 2),
                       np.zeros(2) if ref is None else ref, bool(d["att_sized"]),
                       float(d["elapsed_s"]), window, arr("prior_x"), arr("prior_P"),
                       np.zeros((2, 1, 2)) if sums is None else sums.reshape(2, -1, 2),
                       _noise_state(nab),
                       0 if window is None else int(window.shape[0]), arr("window_guess"),
                       new_rate_noise_state() if rn is None else rn.reshape(2, -1),
                       new_lag_response_state() if lr is None else lr.reshape(2, 2),
                       *_load_step_state(lb, lm, x.shape[0]))
        except (KeyError, AssertionError, ValueError, TypeError) as exc:
            raise ValueError(f"not a saved filter state: {exc!r}") from exc


@dataclass(frozen=True)
class RunOutput:
    """Per-sample outputs of :meth:`Engine.run`.

    ``x``, ``sigma`` (N, n): estimate and √diag P after each sample; ``nis``, ``loglik`` (N,)
    (NaN without a measurement); ``gated`` (N,) bool (rejected or no measurement);
    ``warmup`` (N,) bool (inside the anchored filter's start window); ``att`` (N, 5): the
    attitude input of the Jacobian used (zeros for the paper's EKF, which does not use it);
    ``noise`` (N, 3): the magnetometer noise σ per axis used at each update, nT;
    ``load_step`` (N,) bool: a step of the permanent field was declared at the sample
    (:mod:`.loadstep`).
    """

    x: np.ndarray
    sigma: np.ndarray
    nis: np.ndarray
    gated: np.ndarray
    loglik: np.ndarray
    warmup: np.ndarray
    att: np.ndarray
    noise: np.ndarray
    load_step: np.ndarray

    @classmethod
    def empty(cls, N: int, n: int) -> RunOutput:
        return cls(np.empty((N, n)), np.empty((N, n)), np.full(N, np.nan),
                   np.zeros(N, dtype=np.bool_), np.full(N, np.nan), np.zeros(N, bool),
                   np.zeros((N, 5)), np.zeros((N, 3)), np.zeros(N, dtype=np.bool_))


class Engine:
    """Drives a :class:`FilterState` with one configuration.

    Parameters
    ----------
    config : FilterConfig
        ``kind`` decides whether a new state collects a start window and switches to the
        anchored mode at its end (``ANCHORED``) or stays the paper's EKF (``EKF``).
    """

    def __init__(self, config: FilterConfig | None = None) -> None:
        self.config = config or FilterConfig()
        cfg = self.config
        self.layout: StateLayout = cfg.layout
        self.q_rate = cfg.q_rate
        self.mag_var = float(cfg.mag_noise_nT**2)
        self.att_var = cfg.att_var
        self.gate = float(cfg.gate)
        self.att_params = attitude_params(cfg)
        self.noise_params = cfg.noise_params
        self.load_params = cfg.load_step_params
        self._load_off = np.zeros_like(self.load_params)
        self._ws, self._wj = make_workspace(self.layout.size)

    # ------------------------------------------------------------------ states
    def initial_state(self, inputs: FilterInputs) -> FilterState:
        """The state before the first sample of ``inputs`` (prior of :func:`~.start.initial_state`)."""
        x0, P0 = initial_state(inputs, self.config)
        return self.state_from_prior(x0, P0)

    def state_from_prior(self, x0: np.ndarray, P0: np.ndarray,
                         mode: int | None = None) -> FilterState:
        """A fresh state from a prior.

        With ``mode=None`` the anchored kind starts in its start window (collecting; anchored
        at the prior in ``MODE_FIRST_ESTIMATE``, or in the EKF mode without
        ``FilterConfig.window_first_estimate``) and the EKF kind in the EKF mode.  An explicit
        ``mode`` gives a state without a start window (a restart that keeps its linearization
        anchor at ``x0``).
        """
        x0 = np.array(x0, dtype=float)
        P0 = np.array(P0, dtype=float)
        n = self.layout.size
        if x0.shape != (n,) or P0.shape != (n, n):
            raise ValueError(f"prior of shape {x0.shape}, {P0.shape} does not fit the "
                             f"{n}-state layout")
        collect = mode is None and self.config.kind is FilterKind.ANCHORED
        if mode is None:
            # the start window opens anchored at the prior (window_first_estimate) or in the
            # plain EKF until its first fit
            mode = (MODE_FIRST_ESTIMATE if collect and self.config.window_first_estimate
                    else MODE_EKF)
        st = FilterState(x0.copy(), P0.copy(), x0.copy(), int(mode))
        a0 = float(self.noise_params[2])
        st.noise_ab = _noise_state(None)
        st.noise_ab[0] = a0
        st.noise_ab[1] = float(self.noise_params[3])
        if collect:
            st.window = np.zeros((0, _W_COLS))
            st.window_rows = 0
            st.prior_x, st.prior_P = x0.copy(), P0.copy()
        return st

    def restarted(self, state: FilterState, x: np.ndarray, P: np.ndarray) -> FilterState:
        """Copy of ``state`` (counters, attitude smoother) with a new mean, covariance and anchor.

        For carrying a filter across an interruption or restoring covariance after a change:
        the mode is kept, and a start window in progress is abandoned.
        """
        st = state.copy()
        st.x = np.array(x, dtype=float)
        st.P = np.array(P, dtype=float)
        st.x_lin = st.x.copy()
        if st.window is not None:
            st.window = None
            st.window_rows = 0
            st.window_guess = None
            st.prior_x = st.prior_P = None
        st.counters[CTR_GATED_RUN] = 0
        return st

    # ------------------------------------------------------------------ stepping
    def step(self, state: FilterState, sample: Sample,
             att_jac: np.ndarray | None = None) -> tuple[FilterState, UpdateInfo]:
        """One sample: returns the new state and the update record (``state`` is untouched).

        ``att_jac`` (5,): the attitude input of the Jacobian when the caller computed it with
        :func:`~.attitude.jacobian_attitude` over a whole log (the state's own smoother is then
        not advanced); by default the state's smoother gives it.
        """
        st = state.copy()
        return st, self.advance(st, sample, att_jac)

    def advance(self, state: FilterState, sample: Sample,
                att_jac: np.ndarray | None = None) -> UpdateInfo:
        """One sample, in place on ``state``; returns the update record (see :meth:`step`)."""
        z = np.asarray(sample.mag_nT, float).reshape(1, 3)
        rates = np.asarray(sample.rates_rad_s, float).reshape(1, 3)
        inc = np.asarray(sample.increments, float).reshape(1, 3)
        out = RunOutput.empty(1, self.layout.size)
        att = None if att_jac is None else np.asarray(att_jac, float).reshape(1, 5)
        self._advance_arrays(state, z, np.array([float(sample.pitch_rad)]),
                             np.array([float(sample.roll_rad)]), rates,
                             np.array([float(sample.dt_s)]), inc,
                             np.array([float(sample.extra_var_nT2)]),
                             np.array([bool(sample.skip_update)]), out, 0, att)
        return self._info(out, 0)

    def _info(self, out: RunOutput, k: int) -> UpdateInfo:
        nis = float(out.nis[k])
        gated = bool(out.gated[k])
        used = bool(np.isfinite(nis))
        att = out.att[k].copy()
        xo, so = out.x[k].copy(), out.sigma[k].copy()
        if not used:
            return UpdateInfo(False, gated, np.nan, np.nan, att, xo, so)
        n = self.layout.size
        ws, wj = self._ws, self._wj
        L = wj[:, 4 * n + 3: 4 * n + 6].copy()
        return UpdateInfo(
            True, gated, nis, float(out.loglik[k]), att, xo, so,
            innovation_nT=ws[:, n + WS_H_NU].copy(), H=ws[:, 0:n].copy(),
            S=wj[:, 4 * n: 4 * n + 3].copy(), S_chol=np.tril(L),
            PHt=wj[:, 0:n].T.copy(), gain=None if gated else wj[:, n: 2 * n].T.copy())

    def run(
        self,
        state: FilterState,
        inputs: FilterInputs,
        start: int = 0,
        stop: int | None = None,
        *,
        extra_var_nT2: np.ndarray | None = None,
        skip_update: np.ndarray | None = None,
        att_jac: np.ndarray | None = None,
    ) -> tuple[FilterState, RunOutput]:
        """Run samples ``start … stop−1`` of ``inputs`` from ``state`` (which is untouched).

        Parameters
        ----------
        state : FilterState
        inputs : FilterInputs
        start, stop : int
            Sample range (``stop`` defaults to the end).
        extra_var_nT2 : ndarray (N,), optional
            Extra measurement variance per sample of ``inputs``, nT².
        skip_update : ndarray (N,) bool, optional
            Predict only at these samples of ``inputs``.
        att_jac : ndarray (N, 5), optional
            Attitude inputs of the Jacobian for all of ``inputs`` (see :meth:`step`).

        Returns
        -------
        state : FilterState
            After sample ``stop − 1``.
        output : RunOutput
            ``stop − start`` rows.
        """
        st = state.copy()
        out = self.run_into(st, inputs, start, stop, extra_var_nT2=extra_var_nT2,
                            skip_update=skip_update, att_jac=att_jac)
        return st, out

    def run_into(
        self,
        state: FilterState,
        inputs: FilterInputs,
        start: int = 0,
        stop: int | None = None,
        *,
        extra_var_nT2: np.ndarray | None = None,
        skip_update: np.ndarray | None = None,
        att_jac: np.ndarray | None = None,
    ) -> RunOutput:
        """Like :meth:`run`, advancing ``state`` in place.

        ``att_jac`` (N, 5) of all of ``inputs``: given attitude inputs (see :meth:`step`).
        """
        N = len(inputs)
        stop = N if stop is None else int(stop)
        if not 0 <= start <= stop <= N:
            raise ValueError(f"sample range {start}:{stop} outside 0:{N}")
        sl = slice(start, stop)
        m = stop - start
        ev = (np.zeros(m) if extra_var_nT2 is None
              else np.ascontiguousarray(np.asarray(extra_var_nT2, float)[sl]))
        sk = (np.zeros(m, dtype=np.bool_) if skip_update is None
              else np.ascontiguousarray(np.asarray(skip_update, bool)[sl]))
        out = RunOutput.empty(m, self.layout.size)
        att = None if att_jac is None else np.ascontiguousarray(np.asarray(att_jac, float)[sl])
        self._advance_arrays(state, inputs.mag_nT[sl], inputs.pitch_rad[sl],
                             inputs.roll_rad[sl], inputs.rates_rad_s[sl], inputs.dt_s[sl],
                             inputs.increments[sl], ev, sk, out, 0, att)
        return out

    # ------------------------------------------------------------------ internals
    def _advance_arrays(self, st: FilterState, z: np.ndarray, pitch: np.ndarray,
                        roll: np.ndarray, rates: np.ndarray, dt: np.ndarray, inc: np.ndarray,
                        extra_var: np.ndarray, skip: np.ndarray, out: RunOutput,
                        o0: int, att: np.ndarray | None = None) -> None:
        """Advance over the given rows, splitting where the state must change between rows:
        at the first positive interval (the attitude ring gets its size) and at the end of the
        start window (the anchored fit).  ``att`` (rows, 5): given attitude inputs."""
        m = z.shape[0]
        if att is not None:
            out.att[o0: o0 + m] = att
        rates = shrink_for(self.config, rates, dt, st.rate_noise,
                           st.lag_response[1])  # lag-term rates (.rates)
        if st.load_buf is None or st.load_buf.shape[0] == 1:
            pos = np.flatnonzero(dt > 0)
            if pos.size:  # the step test's window in samples, from the first interval
                st.load_buf, st.load_meta = new_load_step_state(
                    self.layout.size, self.config.load_step_rows(float(dt[pos[0]])))
        k = 0
        while k < m:
            e = m
            if not st.att_sized and att is None:
                pos = np.flatnonzero(dt[k:] > 0)
                if pos.size and pos[0] == 0:
                    self._size_attitude(st, float(dt[k]))
                elif pos.size:
                    e = k + int(pos[0])
            dt_eff = dt[k:e]
            finish_window = False
            if st.window is not None:
                d = np.array(dt_eff, dtype=float)
                if st.n_steps == 0 and d.size:
                    d[0] = 0.0  # the first sample has no interval before it
                # sequential from the elapsed time: the sums of a one-sample-at-a-time run
                el = np.cumsum(np.r_[st.elapsed_s, d])[1:]
                due = self.config.next_window_fit_s(st.elapsed_s)
                j = int(np.searchsorted(el, due, side="left"))
                if j < e - k:
                    e = k + j + 1
                    finish_window = True
                    st.elapsed_s = float(el[j])
                elif e > k:
                    st.elapsed_s = float(el[-1])
            # the paper's EKF never uses the attitude input of the Jacobian: not computed
            compute = att is None and (self.config.kind is FilterKind.ANCHORED
                                       or st.mode != MODE_EKF)
            used = self._kernel(st, z[k:e], pitch[k:e], roll[k:e], rates[k:e], dt[k:e],
                                inc[k:e], extra_var[k:e], skip[k:e], out, o0 + k, o0 + e,
                                compute)
            if st.window is not None:
                out.warmup[o0 + k: o0 + e] = True
                rows = np.empty((e - k, _W_COLS))
                rows[:, _W_Z] = z[k:e]
                rows[:, _W_PITCH] = pitch[k:e]
                rows[:, _W_ROLL] = roll[k:e]
                rows[:, _W_ATT] = out.att[o0 + k: o0 + e]
                rows[:, _W_RATES] = used  # the lag term's rates the steps used
                rows[:, _W_DT] = dt[k:e]
                rows[:, _W_INC] = inc[k:e]
                if st.window_rows == 0:
                    rows[0, _W_DT] = 0.0
                _append_window(st, rows)
                if finish_window:
                    self._anchor(st, final=st.elapsed_s >= self.config.start_window_s)
            k = e

    def _size_attitude(self, st: FilterState, dt: float) -> None:
        """Give the attitude ring its final size (at the first positive interval), carrying
        the samples it holds (their count restarts at what is kept)."""
        st.att_buf, st.att_sums, kept = resize_attitude_ring(
            st.att_buf, int(st.counters[CTR_ATT]), self.config.jacobian_attitude_samples(dt))
        st.counters[CTR_ATT] = kept
        st.att_sized = True

    def _kernel(self, st: FilterState, z: np.ndarray, pitch: np.ndarray, roll: np.ndarray,
                rates: np.ndarray, dt: np.ndarray, inc: np.ndarray, extra_var: np.ndarray,
                skip: np.ndarray, out: RunOutput, a: int, b: int,
                compute_att: bool) -> np.ndarray:
        """Run the compiled steps over rows ``a:b``; returns the rates they used (N, 3)."""
        used = np.empty((max(b - a, 0), 3))
        if b <= a:
            return used
        lay = self.layout
        cfg = self.config
        # the step test runs on the anchored filter after its start window only
        ls_par = (self.load_params if st.window is None and is_anchored(st.mode)
                  else self._load_off)
        run_steps(st.x, st.P, st.x_lin, st.counters, st.att_buf, st.att_sums, st.att_ref,
                  self.att_params, st.noise_ab, self.noise_params, st.lag_response[0],
                  float(cfg.lag_response_share),
                  np.ascontiguousarray(z, dtype=float), np.ascontiguousarray(pitch, dtype=float),
                  np.ascontiguousarray(roll, dtype=float),
                  np.ascontiguousarray(rates, dtype=float), np.ascontiguousarray(dt, dtype=float),
                  np.ascontiguousarray(inc, dtype=float), extra_var, skip, compute_att, out.att[a:b],
                  self.q_rate, self.mag_var, self.att_var, lay.bias_index, lay.lag_index,
                  self.gate, int(st.mode), lay.scale_index, lay.attitude_error_index,
                  float(cfg.attitude_error_tau_s), int(cfg.max_consecutive_gated),
                  float(cfg.gated_recovery_s), self._ws, self._wj, out.x[a:b], out.sigma[a:b],
                  out.nis[a:b], out.gated[a:b], out.loglik[a:b], out.noise[a:b], used,
                  st.load_buf, st.load_meta, ls_par, out.load_step[a:b], lay.eddy_index)
        return used

    def _anchor(self, st: FilterState, final: bool = True) -> None:
        """Fit the start window so far and continue anchored at the fit (the state after the
        last sample is replaced; no output row is rewritten).  At the window's end (``final``)
        the window is dropped; before it (the refits of ``FilterConfig.window_fit_times_s``)
        it keeps growing and the next fit starts again from the prior at its first sample."""
        w = st.window_data
        assert w is not None and st.prior_x is not None and st.prior_P is not None
        x, P, theta0 = fit_start_window(
            self.config, st.prior_x, st.prior_P, np.ascontiguousarray(w[:, _W_Z]),
            np.ascontiguousarray(w[:, _W_PITCH]), np.ascontiguousarray(w[:, _W_ROLL]),
            np.ascontiguousarray(w[:, _W_ATT]), np.ascontiguousarray(w[:, _W_RATES]),
            np.ascontiguousarray(w[:, _W_DT]), np.ascontiguousarray(w[:, _W_INC]),
            st.mag_noise_nT if self.config.noise_adaptive else None, st.window_guess)
        st.x, st.P, st.x_lin = x, P, x.copy()
        # without window_first_estimate the anchor's heading follows the estimate inside the
        # window (kalman.linearize)
        st.mode = (MODE_FIRST_ESTIMATE if final or self.config.window_first_estimate
                   else MODE_ANCHORED)
        if not final:
            st.window_guess = theta0
            return
        st.window_guess = None
        st.window = None
        st.window_rows = 0
        st.prior_x = st.prior_P = None
