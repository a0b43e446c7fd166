"""Rauch–Tung–Striebel fixed-interval smoother for post-flight identification.

Forward pass
    The heading filter, step by step: the state is propagated with
    :func:`~.models.predict_state`, the predicted mean and covariance are saved, and the update is
    the engine's step (:meth:`~.engine.Engine.advance`) with ``dt = 0`` (so it performs exactly
    the filter's measurement update — Joseph form, attitude noise mapped into ``R``, gating and
    gating recovery — and nothing else), with the attitude input of
    :func:`~.attitude.jacobian_attitude`.  No Kalman maths or step policy is duplicated here.
Backward pass
    With ``Φ_k`` the transition from sample ``k−1`` to ``k`` (identity, plus ``Φ[ψ, b] = −Δt_k``
    with the heading-rate-bias state, ``Φ[ψ, s]`` = the input's heading increment with the
    scale-factor state, ``exp(−Δt_k/τ_a)`` on the attitude-error states)::

        C_k   = P_{k|k} Φ_{k+1}ᵀ P_{k+1|k}⁻¹
        x_k^s = x_{k|k} + C_k (x_{k+1}^s − x_{k+1|k})        (heading difference wrapped)
        P_k^s = P_{k|k} + C_k (P_{k+1}^s − P_{k+1|k}) C_kᵀ

Linearization (:class:`Linearization`)
    ``EKF``: Jacobians at the moving filter estimate (one pass).  ``RELINEARIZED`` (default):
    the measurement is linearized on a nominal path, ``h(x) ≈ h(x̄_k) + H̄_k (x − x̄_k)``, first
    the default anchored filter's path (:func:`initial_path`), then the smoothed path of the
    previous pass (Gauss–Newton on the whole flight).  Every linearization point is then informed
    by the whole flight, which removes the start-up overconfidence of the EKF.  ``FIXED``: the
    nominal path is the prior mean carried by the known inputs — a linear-Gaussian smoother
    (its covariance equals the batch information-form answer; tested).

Memory
    The backward pass needs, for every sample, the filtered and predicted mean and covariance:
    ``2·N·n·(n+1)`` floats (N = 18 000 samples of a 30-min 10-Hz log with n = 15: 65 MB).  With
    ``checkpoint_every = m`` only the filtered state at every m-th sample is kept during the
    forward pass; the backward pass re-runs the filter segment by segment from these checkpoints
    (about twice the forward work) and holds ``(N/m + m)·n²`` floats instead — same result.
    The full smoothed covariance history (``N·n²``) is only returned on request.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field, replace

import numpy as np

from ..frames import wrap_angle
from ..progress import WorkCounter
from .attitude import jacobian_attitude
from .batch import cumulative_offsets, turned_angle
from .config import FilterConfig, FilterKind
from .ekf import FilterResult, run_filter
from .engine import Engine, Mode, Sample
from .inputs import FilterInputs
from .layout import FIELD, HEADING, INCLINATION, StateLayout
from .models import measurement_model, predict_state
from .rates import shrunk_inputs
from .start import initial_state
from .stepper import CTR_GATED_RUN

__all__ = [
    "Linearization",
    "SmootherOptions",
    "SmootherResult",
    "initial_path",
    "prior_path",
    "rts_backward_step",
    "smooth",
]


class Linearization(str, enum.Enum):
    """Where the measurement Jacobians of the smoother are evaluated."""

    EKF = "ekf"
    RELINEARIZED = "relinearized"
    FIXED = "fixed"


@dataclass(frozen=True)
class SmootherOptions:
    """Options of :func:`smooth`.

    Attributes
    ----------
    linearization : Linearization
        See the module docstring.
    passes : int
        Relinearized passes after the first EKF pass (``RELINEARIZED`` only), ≥ 1.
    checkpoint_every : int
        0 stores every sample; m > 0 stores every m-th filtered state and recomputes segments.
    keep_covariance : bool
        Return the smoothed covariance of every sample, (N, n, n).
    """

    linearization: Linearization = Linearization.RELINEARIZED
    passes: int = 2
    checkpoint_every: int = 0
    keep_covariance: bool = False

    def __post_init__(self) -> None:
        if self.passes < 1:
            raise ValueError(f"SmootherOptions.passes must be >= 1, got {self.passes}")
        if self.checkpoint_every < 0:
            raise ValueError("SmootherOptions.checkpoint_every must be >= 0")


@dataclass(frozen=True)
class SmootherResult:
    """Output of :func:`smooth` (one row per input sample).

    Attributes
    ----------
    layout : StateLayout
    x, sigma : ndarray (N, n)
        Smoothed estimates (heading wrapped) and their standard deviations.
    x_filtered, sigma_filtered : ndarray (N, n)
        The forward filter of the last pass.
    nis : ndarray (N,)
        Forward-pass normalized innovation squared (NaN where no update).
    gated : ndarray (N,) bool
    P_first, P_last : ndarray (n, n)
        Smoothed covariance at the first and the last sample.
    P : ndarray (N, n, n) | None
        All smoothed covariances (``keep_covariance=True`` only).
    notes : tuple of str
    """

    layout: StateLayout
    x: np.ndarray
    sigma: np.ndarray
    x_filtered: np.ndarray
    sigma_filtered: np.ndarray
    nis: np.ndarray
    gated: np.ndarray
    P_first: np.ndarray
    P_last: np.ndarray
    P: np.ndarray | None = None
    notes: tuple[str, ...] = field(default_factory=tuple)


def _transition(n: int, dt: float, bias_idx: int, turn: float = 0.0,
                scale_idx: int = -1, att_idx: int = -1, att_tau_s: float = 1.0) -> np.ndarray:
    """Φ of :func:`~.models.predict_state` over an interval ``dt`` with the input's heading
    increment ``turn`` (rad)."""
    phi = np.eye(n)
    if att_idx >= 0 and dt > 0:
        phi[att_idx, att_idx] = phi[att_idx + 1, att_idx + 1] = np.exp(-dt / att_tau_s)
    if bias_idx >= 0:
        phi[HEADING, bias_idx] = -dt
    if scale_idx >= 0 and np.isfinite(turn):
        phi[HEADING, scale_idx] = turn
    return phi


def rts_backward_step(
    x_f: np.ndarray,
    P_f: np.ndarray,
    x_p_next: np.ndarray,
    P_p_next: np.ndarray,
    x_s_next: np.ndarray,
    P_s_next: np.ndarray,
    dt_next: float,
    bias_idx: int = -1,
    turn_next: float = 0.0,
    scale_idx: int = -1,
    att_idx: int = -1,
    att_tau_s: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """One RTS backward step from sample ``k+1`` to ``k``.

    Parameters
    ----------
    x_f, P_f : ndarray (n,), (n, n)
        Filtered mean and covariance at ``k``.
    x_p_next, P_p_next : ndarray
        Predicted mean and covariance at ``k+1`` (before its update).
    x_s_next, P_s_next : ndarray
        Smoothed mean and covariance at ``k+1``.
    dt_next : float
        Interval from ``k`` to ``k+1``, s.
    bias_idx : int
        Heading-rate-bias state index or −1.
    turn_next : float
        The heading-rate input's increment from ``k`` to ``k+1``, rad (with ``scale_idx``).
    scale_idx : int
        Heading-rate scale-factor state index or −1.
    att_idx, att_tau_s : int, float
        Attitude-error states' index (−1: none) and Gauss–Markov time constant, s.

    Returns
    -------
    x_s, P_s : ndarray
        Smoothed mean (heading wrapped) and covariance at ``k``.
    """
    n = x_f.size
    phi = _transition(n, dt_next, bias_idx, turn_next, scale_idx, att_idx, att_tau_s)
    # C = P_f Φᵀ P_p⁻¹  ⇔  P_p Cᵀ = Φ P_f  (P_p symmetric)
    cross = phi @ P_f
    try:
        L = np.linalg.cholesky(P_p_next)
        gain = np.linalg.solve(L.T, np.linalg.solve(L, cross)).T
    except np.linalg.LinAlgError:
        gain = (np.linalg.pinv(P_p_next) @ cross).T
    d = x_s_next - x_p_next
    d[HEADING] = wrap_angle(d[HEADING])
    x_s = x_f + gain @ d
    x_s[HEADING] = wrap_angle(x_s[HEADING])
    P_s = P_f + gain @ (P_s_next - P_p_next) @ gain.T
    return x_s, 0.5 * (P_s + P_s.T)


@dataclass
class _Segment:
    """Forward-pass storage over samples ``start … start+len−1``."""

    start: int
    x_f: np.ndarray
    P_f: np.ndarray
    x_p: np.ndarray
    P_p: np.ndarray


class _Forward:
    """The forward filter as a resumable sequence of steps (composes models and the engine)."""

    def __init__(
        self, inputs: FilterInputs, config: FilterConfig, path: np.ndarray | None,
        att_jac: np.ndarray,
    ) -> None:
        self.inp = inputs
        self.cfg = config
        self.lay = config.layout
        self.path = path
        self.att_jac = att_jac
        self.q = config.q_rate
        self.att_tau_s = float(config.attitude_error_tau_s)
        self.engine = Engine(config)
        n = self.lay.size
        mode = Mode.EKF if path is None else Mode.ANCHORED
        self.state = self.engine.state_from_prior(np.zeros(n), np.eye(n), mode)
        self.nis = np.full(len(inputs), np.nan)
        self.gated = np.zeros(len(inputs), dtype=bool)
        self._h = np.zeros(3)
        self._H = np.zeros((3, n))
        self._J = np.zeros((3, 2))
        self.work: WorkCounter | None = None  # progress (magheading.progress.report)

    @property
    def gated_run(self) -> int:
        return int(self.state.counters[CTR_GATED_RUN])

    @gated_run.setter
    def gated_run(self, value: int) -> None:
        self.state.counters[CTR_GATED_RUN] = int(value)

    def predict(self, x: np.ndarray, P: np.ndarray, k: int) -> None:
        inp = self.inp
        dt = float(inp.dt_s[k])
        if dt > 0:
            inc = inp.increments[k]
            predict_state(x, P, self.q, dt, float(inp.rates_rad_s[k, 0]), float(inc[0]),
                          float(inc[1]), float(inc[2]), self.lay.bias_index,
                          self.lay.scale_index, self.lay.attitude_error_index,
                          self.att_tau_s)

    def _engine_update(self, x: np.ndarray, P: np.ndarray, x_lin: np.ndarray, k: int,
                       z: np.ndarray) -> tuple[float, bool]:
        """The engine's update (``dt = 0``) of ``x, P`` linearized at ``x_lin``, in place."""
        inp = self.inp
        st = self.state
        st.x[:] = x
        st.P[:] = P
        st.x_lin[:] = x_lin
        info = self.engine.advance(st, Sample(z, float(inp.pitch_rad[k]), float(inp.roll_rad[k]),
                                              inp.rates_rad_s[k], 0.0, inp.increments[k]),
                                   self.att_jac[k])
        x[:] = st.x
        P[:] = st.P
        return info.nis, info.gated

    def update(self, x: np.ndarray, P: np.ndarray, k: int) -> None:
        z = self.inp.mag_nT[k]
        if self.path is None:  # EKF: Jacobian at the moving estimate
            nis, gated = self._engine_update(x, P, x, k, z)
        else:
            nis, gated = self._update_linearized(x, P, k, z)
        self.nis[k] = nis
        self.gated[k] = gated
        if self.work is not None:
            self.work.add()

    def _update_linearized(self, x: np.ndarray, P: np.ndarray, k: int,
                           z: np.ndarray) -> tuple[float, bool]:
        """Update with ``h`` linearized on the nominal path: ``h(x) ≈ h(x̄) + H̄ (x − x̄)``.

        The engine's step (anchored mode, anchor = x̄) updates a copy of ``x̄`` with the shifted
        measurement ``z − H̄ (x − x̄)``; the same correction is then applied to ``x``.  ``H̄`` is
        evaluated exactly as the step does (at x̄ and the smoothed attitude), so the gain,
        the Joseph covariance and the gate are the filter's own.
        """
        inp = self.inp
        lay = self.lay
        assert self.path is not None
        xbar = self.path[k]
        d = x - xbar
        d[HEADING] = wrap_angle(d[HEADING])
        rates = inp.rates_rad_s[k]
        aj = self.att_jac[k]
        measurement_model(xbar, float(aj[0]), float(aj[1]), float(rates[0]), float(rates[1]),
                          float(rates[2]), lay.bias_index, lay.lag_index,
                          lay.attitude_error_index, self._h, self._H, self._J,
                          lay.eddy_index)
        z_shift = z - self._H @ d
        xc = xbar.copy()
        nis, gated = self._engine_update(xc, P, xbar, k, z_shift)
        corr = xc - xbar
        corr[HEADING] = wrap_angle(corr[HEADING])
        x += corr
        x[HEADING] = wrap_angle(x[HEADING])
        return nis, gated

    def segment(self, x: np.ndarray, P: np.ndarray, start: int, stop: int,
                first_is_filtered: bool) -> _Segment:
        """Run samples ``start … stop−1``; ``x, P`` are the state before ``start``'s prediction
        (or already filtered at ``start`` when ``first_is_filtered``)."""
        n = x.size
        m = stop - start
        seg = _Segment(start, np.empty((m, n)), np.empty((m, n, n)), np.empty((m, n)),
                       np.empty((m, n, n)))
        x = x.copy()
        P = P.copy()
        for j, k in enumerate(range(start, stop)):
            if not (j == 0 and first_is_filtered):
                self.predict(x, P, k)
                seg.x_p[j] = x
                seg.P_p[j] = P
                self.update(x, P, k)
            else:
                seg.x_p[j] = np.nan
                seg.P_p[j] = np.nan
            seg.x_f[j] = x
            seg.P_f[j] = P
        return seg


def _backward(seg: _Segment, x_s_end: np.ndarray, P_s_end: np.ndarray, dt: np.ndarray,
              bias_idx: int, out_x: np.ndarray, out_s: np.ndarray,
              out_P: np.ndarray | None, work: WorkCounter | None = None,
              turn: np.ndarray | None = None, scale_idx: int = -1,
              att: tuple[int, float] = (-1, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """Smooth a segment whose last sample's smoothed values are given; fill outputs
    (``turn`` (N,): the input's heading increments, with the scale-factor state ``scale_idx``;
    ``att``: the attitude-error states' index and time constant)."""
    m = seg.x_f.shape[0]
    x_s, P_s = x_s_end, P_s_end
    last = seg.start + m - 1
    out_x[last] = x_s
    out_s[last] = np.sqrt(np.maximum(np.diag(P_s), 0.0))
    if out_P is not None:
        out_P[last] = P_s
    for j in range(m - 2, -1, -1):
        k = seg.start + j
        x_s, P_s = rts_backward_step(seg.x_f[j], seg.P_f[j], seg.x_p[j + 1], seg.P_p[j + 1],
                                     x_s, P_s, float(dt[k + 1]), bias_idx,
                                     0.0 if turn is None else float(turn[k + 1]), scale_idx,
                                     *att)
        out_x[k] = x_s
        out_s[k] = np.sqrt(np.maximum(np.diag(P_s), 0.0))
        if out_P is not None:
            out_P[k] = P_s
        if work is not None:
            work.add()
    return x_s, P_s


def _one_pass(
    inputs: FilterInputs, config: FilterConfig, x0: np.ndarray, P0: np.ndarray,
    path: np.ndarray | None, att_jac: np.ndarray, checkpoint_every: int, keep_cov: bool,
    work: WorkCounter | None = None,
) -> SmootherResult:
    N = len(inputs)
    lay = config.layout
    n = lay.size
    fw = _Forward(inputs, config, path, att_jac)
    fw.work = work
    out_x = np.empty((N, n))
    out_s = np.empty((N, n))
    xf_all = np.empty((N, n))
    sf_all = np.empty((N, n))
    out_P = np.empty((N, n, n)) if keep_cov else None
    dt = inputs.dt_s
    bias = lay.bias_index
    scale = lay.scale_index
    att = (lay.attitude_error_index, float(config.attitude_error_tau_s))
    turn = inputs.rates_rad_s[:, 0] * dt
    # sample 0: prior (x0, P0) is the state "predicted" at 0 (dt[0] = 0 skips the prediction)
    if checkpoint_every <= 0 or checkpoint_every >= N:
        seg = fw.segment(x0, P0, 0, N, first_is_filtered=False)
        xf_all[:] = seg.x_f
        sf_all[:] = np.sqrt(np.maximum(np.diagonal(seg.P_f, axis1=1, axis2=2), 0.0))
        _, P_first = _backward(seg, seg.x_f[-1], seg.P_f[-1], dt, bias, out_x, out_s,
                               out_P, work, turn, scale, att)
        P_last = seg.P_f[-1].copy()
    else:
        m = checkpoint_every
        starts = list(range(0, N, m))
        ck_x = np.empty((len(starts), n))
        ck_P = np.empty((len(starts), n, n))
        ck_run = np.zeros(len(starts), dtype=int)
        x, P = x0.copy(), P0.copy()
        for i, s in enumerate(starts):
            e = min(s + m, N)
            for k in range(s, e):
                fw.predict(x, P, k)
                fw.update(x, P, k)
                xf_all[k] = x
                sf_all[k] = np.sqrt(np.maximum(np.diag(P), 0.0))
                if k == s:
                    ck_x[i] = x
                    ck_P[i] = P
                    ck_run[i] = fw.gated_run
        x_s, P_s = x.copy(), P.copy()
        P_last = P.copy()
        # re-run each segment [s, e] (inclusive end: the prediction at e is needed) backwards
        saved = (fw.nis.copy(), fw.gated.copy())
        for i in range(len(starts) - 1, -1, -1):
            s = starts[i]
            e = min(s + m, N - 1)
            if e <= s:
                continue
            fw.gated_run = int(ck_run[i])  # same gating decisions as the first run
            seg = fw.segment(ck_x[i], ck_P[i], s, e + 1, first_is_filtered=True)
            x_s, P_s = _backward(seg, x_s, P_s, dt, bias, out_x, out_s, out_P, work, turn,
                                 scale, att)
        fw.nis, fw.gated = saved
        if N == 1:
            out_x[0], out_s[0] = x_s, np.sqrt(np.maximum(np.diag(P_s), 0.0))
        P_first = P_s
    return SmootherResult(lay, out_x, out_s, xf_all, sf_all, fw.nis, fw.gated, P_first,
                          P_last, out_P)


def prior_path(inputs: FilterInputs, x0: np.ndarray, bias_idx: int = -1,
               scale_idx: int = -1) -> np.ndarray:
    """The prior mean carried along the log by the known inputs only, (N, n).

    Heading + integrated rate (times one plus the prior scale factor, minus the prior rate
    bias) + known declination change; inclination and field follow the model increments;
    everything else constant.
    """
    cum, tk = cumulative_offsets(inputs.rates_rad_s, inputs.dt_s, inputs.increments, 0)
    path = np.tile(np.asarray(x0, float), (len(inputs), 1))
    path[:, HEADING] += cum[:, 0]
    if bias_idx >= 0:
        path[:, HEADING] -= x0[bias_idx] * tk
    if scale_idx >= 0:
        path[:, HEADING] += x0[scale_idx] * turned_angle(inputs.rates_rad_s, inputs.dt_s, 0)
    path[:, HEADING] = wrap_angle(path[:, HEADING])
    path[:, INCLINATION] += cum[:, 1]
    path[:, FIELD] += cum[:, 2]
    return path


def initial_path(inputs: FilterInputs, config: FilterConfig,
                 filtered: FilterResult | None = None) -> np.ndarray:
    """First linearization path of the relinearized smoother, (N, n).

    The default anchored filter (:func:`~.ekf.run_filter`, or its result ``filtered``), whose
    start-window outputs (the plain EKF's, unreliable) are replaced by its first anchored state
    carried backwards with the known inputs.
    """
    fr = filtered or run_filter(inputs, replace(config, kind=FilterKind.ANCHORED))
    path = fr.x.copy()
    settled = np.flatnonzero(~fr.warmup)
    if settled.size == 0:  # log shorter than the start window: the EKF's final state
        k0 = len(inputs) - 1
    else:
        k0 = int(settled[0])
    cum, tk = cumulative_offsets(inputs.rates_rad_s, inputs.dt_s, inputs.increments, 0)
    turned = turned_angle(inputs.rates_rad_s, inputs.dt_s, 0)
    lay = config.layout
    for k in range(k0):
        path[k] = fr.x[k0]
        path[k, HEADING] = fr.x[k0, HEADING] - (cum[k0, 0] - cum[k, 0])
        if lay.yaw_rate_bias:
            path[k, HEADING] += fr.x[k0, lay.bias_index] * (tk[k0] - tk[k])
        if lay.yaw_rate_scale:
            path[k, HEADING] -= fr.x[k0, lay.scale_index] * (turned[k0] - turned[k])
        path[k, INCLINATION] -= cum[k0, 1] - cum[k, 1]
        path[k, FIELD] -= cum[k0, 2] - cum[k, 2]
    path[:, HEADING] = wrap_angle(path[:, HEADING])
    return path


def smooth(
    inputs: FilterInputs,
    config: FilterConfig | None = None,
    options: SmootherOptions | None = None,
    *,
    x0: np.ndarray | None = None,
    P0: np.ndarray | None = None,
    path: np.ndarray | None = None,
) -> SmootherResult:
    """Fixed-interval RTS smoothing of a whole log.

    Parameters
    ----------
    inputs : FilterInputs
        From :func:`~.inputs.prepare_inputs`.
    config : FilterConfig, optional
        Priors, noise levels, random walks, optional states (``kind`` is ignored).
    options : SmootherOptions, optional
    x0, P0 : ndarray, optional
        Prior at the first sample (default :func:`~.ekf.initial_state`).
    path : ndarray (N, n), optional
        First linearization path of ``RELINEARIZED`` (default :func:`initial_path`; e.g. the
        truth of a simulation for a bound-like run).

    Returns
    -------
    SmootherResult
    """
    config = config or FilterConfig()
    opt = options or SmootherOptions()
    if x0 is None or P0 is None:
        x0d, P0d = initial_state(inputs, config)
        x0 = x0d if x0 is None else np.asarray(x0, float)
        P0 = P0d if P0 is None else np.asarray(P0, float)
    N = len(inputs)
    n = config.layout.size
    if N < 1:
        raise ValueError("smooth: empty input")
    att_jac = jacobian_attitude(inputs.pitch_rad, inputs.roll_rad, inputs.dt_s, config)
    args = (att_jac, opt.checkpoint_every)
    # progress: updates (forward, and the re-runs of a checkpointed backward pass) + backward steps
    per_pass = (2 if opt.checkpoint_every <= 0 or opt.checkpoint_every >= N else 3) * N
    work = WorkCounter(per_pass * (opt.passes if opt.linearization is Linearization.RELINEARIZED
                                   else 1))
    notes: list[str] = list(inputs.notes)
    filtered: FilterResult | None = None
    if config.noise_adaptive:
        # the smoother holds R fixed: at the noise the adaptive forward filter ended with
        filtered = run_filter(inputs, replace(config, kind=FilterKind.ANCHORED))
        noise = float(np.sqrt(np.mean(filtered.final_state.mag_noise_nT ** 2)))
        config = replace(config, adaptive_noise=False, mag_noise_nT=noise)
        notes.append(f"magnetometer noise held at {noise:.3g} nT (estimated by the filter)")
    # the lag term's rates shrunk once over the whole log (causal: what the forward filter
    # does sample by sample); the passes and their checkpointed re-runs then take them as given
    inputs = shrunk_inputs(inputs, config)
    # the passes model no step of the permanent field (their updates step with dt = 0, so the
    # forward filter's step test would never arm anyway): a switched load is a random walk here
    config = replace(config, lag_rate_shrink_sigmas=0.0, lag_rate_delay_samples=0,
                     lag_response_share=0.0, load_steps=False)
    if opt.linearization is Linearization.FIXED:
        lin = prior_path(inputs, x0, config.layout.bias_index, config.layout.scale_index)
        res = _one_pass(inputs, config, x0, P0, lin, *args, opt.keep_covariance, work)
        work.finish()
        notes.append("fixed linearization on the prior path (linear-Gaussian smoother)")
        return replace(res, notes=tuple(notes))
    if opt.linearization is Linearization.EKF:
        res = _one_pass(inputs, config, x0, P0, None, *args, opt.keep_covariance, work)
        work.finish()
        return replace(res, notes=tuple(notes))
    if path is None:
        lin = initial_path(inputs, config, filtered)
        notes.append(f"relinearized smoother: anchored-filter path + {opt.passes} pass(es)")
    else:
        lin = np.asarray(path, float)
        if lin.shape != (N, n):
            raise ValueError(f"path must have shape {(N, n)}, got {lin.shape}")
    last: SmootherResult | None = None
    for i in range(opt.passes):
        last = _one_pass(inputs, config, x0, P0, np.ascontiguousarray(lin), *args,
                         opt.keep_covariance and i == opt.passes - 1, work)
        lin = last.x
    work.finish()
    if last is None:  # SmootherOptions already rejects passes < 1
        raise ValueError(f"SmootherOptions.passes must be >= 1, got {opt.passes}")
    return replace(last, notes=tuple(notes))
