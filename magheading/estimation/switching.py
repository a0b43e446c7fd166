"""Switching-structure heading filter for abrupt changes of the carrier field (SPEC §4).

A payload release or a piece of equipment switched on makes the Poisson coefficients jump at an
unknown time.  The filter here is an IMM-type filter with two structures:

* structure 0, *nominal*: the coefficients follow their slow random walks;
* structure 1, *changed*: a change has happened since the last re-arm.  It is absorbing
  (``1 → 0`` has probability zero) and entered from the nominal structure with a hazard
  ``λ`` per second.

Each structure has its own estimation channel (:class:`~.changes.Channel`: an engine state
advanced with the engine's own step, whose update record supplies the likelihood).  In the mixing step
the jump ("restoration") covariance ``Q_jump`` is added only on the nominal→changed branch,
heading differences are wrapped, and the channel likelihoods are combined in log space.  When
the change probability exceeds a threshold the filter *collapses*: the nominal channel takes the
changed channel's estimate (re-anchored there), the probability is reset and the filter is armed
again, so repeated changes are followed.

Entry point: :func:`estimate_switching` (record in; the estimate table of
:data:`~.api.OUTPUT_COLUMNS` plus ``change_prob``, ``structure`` and ``disturbed``; and a list
of :class:`~.changes.ChangeEvent`).  The comparators (EKF + CUSUM, GLR, known change time)
live in :mod:`.detectors`; both share the machinery of :mod:`.changes`.

Changes inside the start window: with the anchored start the test runs from the window's
first refit on, on the innovations of the filter anchored at the refits (each refit fits only
samples before it, so this stays causal); a change declared there restarts the start window at
the declaration, with the collapsed estimate as prior (``SwitchingConfig.detect_in_window``;
off: the structure probabilities start after the window).

Arming: the filter is armed — at the start and again after every declaration — only once the
nominal channel fits its data (the NIS band and gated share of the ``health`` column over the
last ``rearm_s``); a model that still fails after a declaration is left to ``health`` instead of
being declared again every ``rearm_s``.

Misfit: the arming and declaration tests judge the nominal channel's NIS without the
engine's inflation for correlated innovations (``SwitchingConfig.misfit_nis``; the inflation
grows after a change until the misfit no longer shows), and a declaration needs the window's
mean NIS above both its χ² band and ``declare_nis_ratio`` times its usual level
(``declare_nis_rule``).
Identification: while the carrier turns, a change is declared only once the nominal model has
fitted its data after the carrier had turned ``declare_verified_deg`` (a still start leaves the
coefficients unidentified, and the first rotations make such a model fail without any change);
while it is still, a jump of the measured field cannot come from coefficient errors and is
declared as before.

Return to a known model (``SwitchingConfig.revert``): the model in force before a declaration
is kept, and after it each sample is also predicted with that model (a probe channel: the
current channel with the kept carrier field).  The likelihood ratio of the kept model to the
current one over a short trailing window — or, at a declared change, to the changed channel
since the change was suspected — declares a return to the kept model (a payload attached and
then removed) and restores it.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import pandas as pd
from scipy.stats import chi2

from ..frames import dcm_body_to_nav, wrap_angle
from .changes import (
    ChangeEvent,
    ChangeMethod,
    ChangeRun,
    Channel,
    MisfitNis,
    NisRule,
    StartedFilter,
    SwitchingConfig,
    begin_change_run,
    body_rate,
    drop_window,
    jump_covariance,
    motion_noise_var,
    start_filter,
)
from .detectors import run_cusum, run_glr, run_known_time
from .disturbance import DisturbanceMonitor
from .engine import Engine
from .inputs import FilterInputs, SiteOverride, prepare_inputs
from .layout import HEADING, INDUCED, PERMANENT
from .output import estimate_frame
from .ratelimit import block_factor, block_inputs, row_sources

__all__ = [
    "ChangeMethod",
    "SwitchingConfig",
    "ChangeEvent",
    "ChangeRun",
    "Channel",
    "StartedFilter",
    "start_filter",
    "jump_covariance",
    "body_rate",
    "motion_noise_var",
    "mix_pair",
    "run_switching",
    "estimate_switching",
    "estimate_changes",
    "events_path",
    "events_to_json",
]


def _wrapped_diff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = a - b
    d[HEADING] = math.atan2(math.sin(d[HEADING]), math.cos(d[HEADING]))
    return d


def mix_pair(x0: np.ndarray, P0: np.ndarray, w0: float, x1: np.ndarray, P1: np.ndarray,
             w1: float) -> tuple[np.ndarray, np.ndarray]:
    """Moment-matched mixture of two Gaussians with wrapped heading differences.

    Returns the mixture mean (heading wrapped) and covariance (spread of the means included).
    """
    s = w0 + w1
    w0, w1 = w0 / s, w1 / s
    d = _wrapped_diff(x1, x0)
    xm = x0 + w1 * d
    xm[HEADING] = math.atan2(math.sin(xm[HEADING]), math.cos(xm[HEADING]))
    d0 = _wrapped_diff(x0, xm)
    d1 = _wrapped_diff(x1, xm)
    Pm = w0 * (P0 + np.outer(d0, d0)) + w1 * (P1 + np.outer(d1, d1))
    return xm, Pm


# ------------------------------------------------------------------ the switching filter
def run_switching(
    inputs: FilterInputs,
    config: SwitchingConfig | None = None,
    progress: Callable[[float], None] | None = None,
    started: StartedFilter | None = None,
    event_times_s: tuple[float, ...] = (),
) -> ChangeRun:
    """Two-structure switching filter over a whole log.

    Parameters
    ----------
    inputs : FilterInputs
    config : SwitchingConfig, optional
    progress : callable, optional
        Called with the fraction done (0–1) every few thousand samples.
    started : StartedFilter, optional
        A start already computed by :func:`start_filter` for these inputs (shared between
        methods in Monte Carlo loops; it is not modified).
    event_times_s : tuple of float
        Known change times, s: at each the covariance is restored on both channels and the
        filter re-armed (a declared event with probability 1), as for the known-time oracle.

    Returns
    -------
    ChangeRun
    """
    cfg0 = config or SwitchingConfig()
    su = begin_change_run(inputs, cfg0, started, event_times_s, cfg0.detect_in_window)
    cfg, lay, out, sf, known, Qj, ch0 = (su.config, su.layout, su.out, su.started, su.known,
                                         su.jump_cov, su.channel)
    N = len(inputs)
    ch1 = ch0.copy()
    drop_window(ch1.state)
    log_mu0, log_mu1 = 0.0, -np.inf
    detections: list[tuple[int, float]] = []
    returns: set[int] = set()  # positions in detections that are returns to the kept model
    monitor = (DisturbanceMonitor(inputs, lay, cfg.disturbance_config) if cfg.disturbance
               else None)
    t = inputs.time_s
    last_det = -np.inf
    xvar = motion_noise_var(inputs, cfg.rate_noise_s)
    qj_diag = np.diag(Qj)
    converged = True
    pending: int | None = None  # onset index of a change awaiting confirmation
    buf: list[tuple[np.ndarray, np.ndarray]] = []
    onsets: list[int] = []
    fit = _FitWindow(cfg.rearm_s, cfg.filter.gate, cfg.rearm_nis_alpha, cfg.rearm_gated_share)
    latched = False  # armed by the model-fit test (until the next declaration)
    failing = (_FitWindow(cfg.declare_nis_window_s, cfg.filter.gate, cfg.rearm_nis_alpha,
                          cfg.rearm_gated_share, cfg.declare_baseline_s)
               if cfg.declare_nis_window_s > 0 else None)
    white = cfg.misfit_nis is MisfitNis.WHITE
    rev = _Reversion(cfg, white) if cfg.revert else None
    turned = _turned_since(inputs, cfg.declare_still_s)
    rotation = _rotation_integral(inputs)
    verify_rad = math.radians(cfg.declare_verified_deg)
    still_rad = math.radians(cfg.declare_still_deg)
    # the model fitted after the carrier turned, since the start (and, with
    # declare_verify_after_change, since the last declaration) / since the last declaration
    ident = _Identification(t, rotation, verify_rad, cfg.rearm_s, sf.start)
    ident_now = _Identification(t, rotation, verify_rad, cfg.rearm_s, sf.start)
    for k in range(sf.start, N):
        if k in known:
            if rev is not None:
                rev.keep(ch0, _baseline(failing))
                ident_now.reset(k)
            ch0.restore(Qj)
            ch1.assign(ch0, window=False)
            log_mu0, log_mu1 = 0.0, -np.inf
            detections.append((k, 1.0))
            onsets.append(k)
            last_det = t[k]
            pending = None
            if monitor is not None:
                monitor.rearm(k)
        if not converged:
            converged = _coefficients_converged(ch0.P, qj_diag, cfg.rearm_sigma_fraction)
            if not converged:
                ch1.assign(ch0, window=False)
                log_mu0, log_mu1 = 0.0, -np.inf
        fits_now = None
        if not latched and t[k] - last_det >= cfg.rearm_s:
            fits_now = fit.fits()
            latched = fits_now
        fits_now = ident.update(k, last_det, fit, fits_now)
        if rev is not None and rev.kept is not None:
            ident_now.update(k, last_det, fit, fits_now)
        if not latched and pending is None and np.isfinite(log_mu1):
            # not armed yet: no change probability accumulates
            ch1.assign(ch0, window=False)
            log_mu0, log_mu1 = 0.0, -np.inf
        armed = latched and converged and t[k] - last_det >= cfg.rearm_s
        mu1_prev = math.exp(log_mu1) if np.isfinite(log_mu1) else 0.0
        dt = inputs.dt_s[k]
        pi = -math.expm1(-cfg.hazard_per_s * dt) if dt > 0 else 0.0
        # prediction of the structure probabilities (absorbing change structure)
        lp0 = log_mu0 + math.log1p(-pi) if pi < 1 else -np.inf
        lp_01 = log_mu0 + math.log(pi) if pi > 0 else -np.inf
        lp1 = np.logaddexp(log_mu1, lp_01)
        # mixing: the changed channel gets the nominal branch with the jump covariance added
        if np.isfinite(lp_01):
            w01 = math.exp(lp_01 - lp1)
            w11 = 1.0 - w01
            if w11 <= 0.0:
                x1, P1 = ch0.x.copy(), ch0.P + Qj
            else:
                x1, P1 = mix_pair(ch1.x, ch1.P, w11, ch0.x, ch0.P + Qj, w01)
            ch1.x[:] = x1
            ch1.P[:] = P1
            ch1.x_lin[:] = ch0.x_lin
        skip = monitor.check(k, ch0.x) if monitor is not None else False
        in_window = ch0.state.in_start_window
        due = cfg.filter.next_window_fit_s(ch0.state.elapsed_s) if in_window else np.inf
        if rev is not None:
            # before ch0 moves on to sample k (in a confirmation window ch0 only predicts; the
            # probe still updates with the kept model)
            rev.predict(ch0, inputs, k, skip, xvar[k], carry=pending is not None)
        if pending is None:
            nis0, g0, l0 = ch0.step(inputs, k, skip, extra_var=xvar[k])
        else:
            # confirmation window: the nominal channel only predicts (its innovation is the
            # residual of the pre-change coefficients); its likelihood comes from a copy
            probe = ch0.copy()
            drop_window(probe.state)
            nis0, g0, l0 = probe.step(inputs, k, skip, extra_var=xvar[k])
            if np.isfinite(l0):
                buf.append((probe.nu.copy(), np.array([ch0.x[HEADING], inputs.pitch_rad[k],
                                                       inputs.roll_rad[k]])))
            ch0.step(inputs, k, True)
        refit = in_window and (not ch0.state.in_start_window or ch0.state.elapsed_s >= due)
        if refit and pending is None:
            # the window was refitted after this sample: the changed channel restarts from the
            # refit (the change test goes on from the new nominal estimate)
            ch1.assign(ch0, window=False)
            log_mu0, log_mu1 = 0.0, -np.inf
        else:
            _, _, l1 = ch1.step(inputs, k, skip, extra_var=xvar[k])
        nis_fit = (probe.nis_white if pending is not None else ch0.nis_white) if white else nis0
        fit.add(t[k], nis_fit, g0)
        if failing is not None:
            failing.add(t[k], nis_fit, g0, baseline=pending is None and mu1_prev < 0.5)
        out.nis[k] = nis0
        out.gated[k] = g0
        out.disturbed[k] = skip
        if refit and pending is None:
            a0, a1 = 0.0, -np.inf
        elif np.isfinite(l0) and np.isfinite(l1):
            a0, a1 = lp0 + l0, lp1 + l1
        else:
            a0, a1 = lp0, lp1
        norm = np.logaddexp(a0, a1)
        log_mu0, log_mu1 = a0 - norm, a1 - norm
        mu1 = math.exp(log_mu1)
        out.prob[k] = mu1
        declare = False
        if (mu1 > cfg.threshold and pending is None and armed
                and ((failing is not None
                      and not failing.fails(cfg.declare_nis_ratio,
                                            both=cfg.declare_nis_rule is NisRule.BOTH))
                     or not (ident.done or turned[k] < still_rad))):
            # the nominal model still fits its data, or it was never identified and the
            # carrier turns (its misfit is no news): no change of the own field
            ch1.assign(ch0, window=False)
            log_mu0, log_mu1 = 0.0, -np.inf
            mu1 = 0.0
        if pending is not None:
            if t[k] - t[pending] >= cfg.confirm_s:
                body_fixed = _body_fixed(buf, cfg.body_spread_max, cfg.body_drift_max,
                                         cfg.body_nav_ratio, cfg.confirm_rotation_deg)
                if mu1 > cfg.threshold and body_fixed:
                    declare = True
                else:
                    # the disagreement did not persist as a body-fixed jump: no own-field change;
                    # the nominal channel did not use the window's samples (flagged)
                    out.disturbed[pending:k + 1] = True
                    ch1.assign(ch0, window=False)
                    log_mu0, log_mu1 = 0.0, -np.inf
                    pending = None
                    buf = []
                    if monitor is not None:
                        monitor.rearm(k)
        elif mu1 > cfg.threshold and armed and cfg.confirm_s > 0:
            pending = k
            buf = []
        elif mu1 > cfg.threshold and monitor is not None and monitor.world_fixed():
            # an external source explains the disagreement: no change of the own field
            ch1.assign(ch0, window=False)
            log_mu0, log_mu1 = 0.0, -np.inf
            out.disturbed[k] = True
        elif mu1 > cfg.threshold and armed:
            declare = True
        back = False
        if rev is not None:
            mu_r = rev.update(ch0, t[k])
            rev.against_new(ch1, mu1 >= 0.5, t[k])
            both = cfg.declare_nis_rule is NisRule.BOTH
            # a return by the likelihood ratio outside a confirmation window; a confirmed
            # change that the kept model explains better than the changed channel is a return
            back = ((pending is None and mu_r > cfg.threshold and t[k] - last_det >= cfg.rearm_s
                     and (ident_now.done or turned[k] < still_rad)
                     and not rev.window.fails(cfg.declare_nis_ratio, both=both))
                    or (declare and rev.explains_change(cfg.declare_nis_ratio, both)))
        if back:
            # the kept model explains the data again: return to it (keep the one left)
            assert rev is not None and rev.probe is not None
            mu_back = mu1 if declare else mu_r
            declare = False
            returns.add(len(detections))
            detections.append((k, mu_back))
            onsets.append(k if pending is None else pending)
            pending = None
            buf = []
            last_det = t[k]
            ch0_in_window = ch0.state.in_start_window
            base_left = _baseline(failing)
            left = rev.recent if rev.recent is not None else _KeptModel.of(ch0, base_left)
            if failing is not None:
                failing.baseline = rev.kept_baseline
            ch0.assign(rev.probe)
            ch0.reanchor()
            if ch0_in_window:
                ch0.restart_window(ch0.x, ch0.P)
            rev.keep_model(left)
        if declare:
            # collapse on the changed structure and re-arm
            detections.append((k, mu1))
            onsets.append(k if pending is None else pending)
            pending = None
            buf = []
            last_det = t[k]
            if rev is not None:
                rev.keep(ch0, _baseline(failing))
            ch0_in_window = ch0.state.in_start_window
            ch0.assign(ch1)
            ch0.reanchor()
            if ch0_in_window:
                # the window's later refits must not mix samples from before the change
                ch0.restart_window(ch0.x, ch0.P)
        if declare or back:
            ch1.assign(ch0, window=False)
            log_mu0, log_mu1 = 0.0, -np.inf
            latched = False
            if cfg.declare_verify_after_change:
                ident.reset(k)
            ident_now.reset(k)
            fit.clear()
            converged = not math.isfinite(cfg.rearm_sigma_fraction)
            if monitor is not None:
                monitor.rearm(k)
            out.store(k, ch0.x, ch0.P, ch0)
            out.structure[k] = 1
        elif refit and pending is None and ch0.info is not None:
            # the window was refitted after this sample: its row is the step's estimate, as in
            # the plain filter (the fit's state carries on from the next sample)
            out.store_row(k, ch0.info)
        elif log_mu1 == -np.inf:
            out.store(k, ch0.x, ch0.P, ch0)
        else:
            xm, Pm = mix_pair(ch0.x, ch0.P, 1.0 - mu1, ch1.x, ch1.P, mu1)
            out.store(k, xm, Pm, ch0)
            out.structure[k] = int(mu1 > 0.5)
        if rev is not None and pending is None and not (declare or back):
            rev.note(ch0, _baseline(failing), unsuspected=mu1_prev < 0.5 and mu1 < 0.5)
        if progress is not None and k % 5000 == 0:
            progress(k / N)
    if progress is not None:
        progress(1.0)
    return out.finish(inputs, lay, detections, cfg.settle_s, ChangeMethod.SWITCHING, onsets,
                      frozenset(returns))


#: The 12 carrier-field coefficients (induced a…k, then permanent P, Q, R) in the state.
_COEFF = slice(INDUCED.start, PERMANENT.stop)


@dataclass
class _KeptModel:
    """A carrier-field model kept for the reversion test.

    Attributes
    ----------
    x, x_lin : ndarray (12,)
        The coefficients and their linearization anchor (induced dimensionless, permanent nT).
    P : ndarray (12, 12)
        Their covariance.
    noise_ab : ndarray (5, 3)
        The adaptive magnetometer-noise state that went with them (engine ``noise_ab``).
    baseline : float
        The usual un-inflated NIS of the model (NaN: not known).
    """

    x: np.ndarray
    x_lin: np.ndarray
    P: np.ndarray
    noise_ab: np.ndarray
    baseline: float

    @classmethod
    def of(cls, ch: Channel, baseline: float) -> _KeptModel:
        st = ch.state
        return cls(st.x[_COEFF].copy(), st.x_lin[_COEFF].copy(), st.P[_COEFF, _COEFF].copy(),
                   st.noise_ab.copy(), float(baseline))


def _with_model(ch: Channel, model: _KeptModel) -> Channel:
    """A copy of ``ch`` (without its start window) carrying ``model``'s carrier field.

    The coefficients, their anchor and covariance and the noise state are the kept model's;
    heading, inclination, field and the optional states with their covariance are ``ch``'s,
    uncorrelated with the kept coefficients.
    """
    st = ch.state
    window = st.window
    st.window = None  # the window buffer is not copied (the copy drops it anyway)
    try:
        probe = ch.copy()
    finally:
        st.window = window
    drop_window(probe.state)
    ps = probe.state
    ps.x[_COEFF] = model.x
    ps.x_lin[_COEFF] = model.x_lin
    ps.P[_COEFF, :] = 0.0
    ps.P[:, _COEFF] = 0.0
    ps.P[_COEFF, _COEFF] = model.P
    ps.noise_ab[:] = model.noise_ab
    return probe


class _Identification:
    """Has the nominal model fitted its data after the carrier turned?

    Set once the arming test (``fit``) passes over a window of ``window_s`` that starts after
    the carrier has turned by ``verify_rad`` (the integrated body rate ``rotation``, rad)
    since the reference sample (the start, or the last :meth:`reset`); and no earlier than
    ``window_s`` after the last declaration.  ``verify_rad <= 0``: always set.
    """

    def __init__(self, t: np.ndarray, rotation: np.ndarray, verify_rad: float,
                 window_s: float, start: int) -> None:
        self.t, self.rotation = t, rotation
        self.verify_rad, self.window_s = float(verify_rad), float(window_s)
        self.reset(start)

    def reset(self, k: int) -> None:
        """Start again from sample ``k``."""
        self.done = self.verify_rad <= 0
        self.rot_ref = float(self.rotation[k])
        self.t_turned = math.inf  # when the carrier had turned verify_rad since then

    def update(self, k: int, last_det: float, fit: _FitWindow,
               fits_now: bool | None) -> bool | None:
        """Advance to sample ``k``; returns the arming test's result if it was evaluated
        (``fits_now`` when given: the test of this sample already made)."""
        if self.done:
            return fits_now
        t = self.t[k]
        if not math.isfinite(self.t_turned) and self.rotation[k] - self.rot_ref >= self.verify_rad:
            self.t_turned = float(t)
        if t - self.t_turned >= self.window_s and t - last_det >= self.window_s:
            # the whole arming window lies after the turn: the fit tests the coefficients
            if fits_now is None:
                fits_now = fit.fits()
            self.done = fits_now
        return fits_now


def _baseline(failing: _FitWindow | None) -> float:
    return failing.baseline if failing is not None else math.nan


class _Reversion:
    """The return-to-a-known-model test of the switching filter (``SwitchingConfig.revert``).

    After a declaration the model in force before it is kept (:meth:`keep`).  Every sample is
    then also processed by a probe channel: the current nominal channel before the sample with
    the kept carrier field (:func:`_with_model`), stepped over the sample.  The log-likelihood
    ratio of the probe to the nominal channel (each NIS clipped at the gate; un-inflated when
    ``white``) is summed over the trailing ``window_s``; with the prior probability
    ``1 − exp(−λ window_s)`` of a return within the window it gives the posterior probability
    of "back to the kept model over the window" that :meth:`update` returns.  The probe's NIS
    also fill a declaration-test window (``window``) judged against the kept model's usual NIS.
    """

    def __init__(self, cfg: SwitchingConfig, white: bool) -> None:
        self.white = white
        self.gate = float(cfg.filter.gate) if np.isfinite(cfg.filter.gate) else math.inf
        self.kept: _KeptModel | None = None
        self.recent: _KeptModel | None = None  # the nominal model while no change is suspected
        self.probe: Channel | None = None
        self.window_s = cfg.declare_nis_window_s if cfg.declare_nis_window_s > 0 else cfg.rearm_s
        prior = -math.expm1(-cfg.hazard_per_s * self.window_s)
        self.log_prior_odds = math.log(prior) - math.log1p(-prior)
        self.window = _FitWindow(self.window_s, cfg.filter.gate, cfg.rearm_nis_alpha,
                                 cfg.rearm_gated_share)
        self.ratios: deque[tuple[float, float]] = deque()  # (t, log-likelihood ratio)
        self.sum_ratio = 0.0
        # since a change is suspected: the probe against the changed channel
        self.suspect = _FitWindow(math.inf, cfg.filter.gate, cfg.rearm_nis_alpha,
                                  cfg.rearm_gated_share)
        self.vs_new = 0.0  # log-likelihood ratio of the probe to the changed channel
        self.prob = 0.0  # probability of the return after the last sample

    @property
    def kept_baseline(self) -> float:
        return self.kept.baseline if self.kept is not None else math.nan

    def keep(self, ch0: Channel, baseline: float) -> None:
        """At a declaration: keep the model in force before the change was suspected (the
        nominal channel's latest unsuspected model, or its model now)."""
        self.keep_model(self.recent if self.recent is not None
                        else _KeptModel.of(ch0, baseline))

    def keep_model(self, model: _KeptModel) -> None:
        """Keep ``model`` and start the test afresh."""
        self.kept = model
        self.recent = None
        self.probe = None
        self.prob = 0.0
        self.ratios.clear()
        self.sum_ratio = 0.0
        self.window.clear()
        self.window.baseline = model.baseline
        self.suspect.clear()
        self.suspect.baseline = model.baseline
        self.vs_new = 0.0

    def note(self, ch0: Channel, baseline: float, unsuspected: bool) -> None:
        """After a sample: remember the nominal model while neither a change nor a return to
        the kept model is suspected."""
        if unsuspected and self.prob < 0.5:
            self.recent = _KeptModel.of(ch0, baseline)

    def predict(self, ch0: Channel, inputs: FilterInputs, k: int, skip: bool,
                extra_var: float, carry: bool = False) -> None:
        """Step the probe over sample ``k`` (call before the nominal channel's step).

        ``carry`` (inside a confirmation window, where the nominal channel only predicts):
        the probe goes on from its own state after the last sample instead of being built
        again from the nominal channel, so that it keeps its heading updated like the
        changed channel it is compared with.
        """
        if self.kept is None:
            self.probe = None
            return
        if not (carry and self.probe is not None):
            self.probe = _with_model(ch0, self.kept)
        self.probe.step(inputs, k, skip, extra_var=extra_var)

    def _loglik(self, ch: Channel) -> tuple[float, float]:
        """(clipped NIS, log-likelihood up to a constant) of the channel's last update."""
        info = ch.info
        if info is None or not info.used:
            return math.nan, math.nan
        if self.white:
            nis, logdet = ch.nis_white, ch.logdet_white
        else:
            assert info.S_chol is not None
            nis, logdet = info.nis, float(2.0 * np.sum(np.log(np.diag(info.S_chol))))
        if not (math.isfinite(nis) and math.isfinite(logdet)):
            return math.nan, math.nan
        v = min(nis, self.gate)
        return v, -0.5 * (v + logdet)

    def update(self, ch0: Channel, t: float) -> float:
        """Probability of the return after the sample at time ``t`` (call after the nominal
        channel's step; 0 without a kept model)."""
        if self.probe is None:
            return 0.0
        v_r, l_r = self._loglik(self.probe)
        _, l_c = self._loglik(ch0)
        gated = bool(self.probe.info is not None and self.probe.info.gated)
        self.window.add(t, v_r, gated)
        if math.isfinite(l_r) and math.isfinite(l_c):
            self.ratios.append((t, l_r - l_c))
            self.sum_ratio += l_r - l_c
        while self.ratios and self.ratios[0][0] <= t - self.window_s:
            self.sum_ratio -= self.ratios.popleft()[1]
        z = self.sum_ratio + self.log_prior_odds
        self.prob = 1.0 / (1.0 + math.exp(-z)) if z > -700 else 0.0
        return self.prob

    def against_new(self, ch1: Channel, suspected: bool, t: float) -> None:
        """While a change is suspected (the change probability at least 0.5), accumulate the
        probe against the changed channel ``ch1`` (call after both stepped over the sample);
        otherwise start afresh."""
        if self.probe is None or not suspected:
            self.suspect.clear()
            self.vs_new = 0.0
            return
        v_r, l_r = self._loglik(self.probe)
        _, l_1 = self._loglik(ch1)
        self.suspect.add(t, v_r, bool(self.probe.info is not None and self.probe.info.gated))
        if math.isfinite(l_r) and math.isfinite(l_1):
            self.vs_new += l_r - l_1

    def explains_change(self, ratio: float, both: bool) -> bool:
        """At a declared change: do the samples since it was suspected favour the kept model
        over the changed channel (log-likelihood ratio above 0), the kept model not failing on
        them (:meth:`_FitWindow.fails` against its usual NIS)?  Then the change is a return."""
        return (self.probe is not None and self.suspect.n_taken > 0 and self.vs_new > 0.0
                and not self.suspect.fails(ratio, both=both))


class _FitWindow:
    """Trailing window of the nominal channel's NIS: does the model fit (the arming test)?

    Over the last ``window_s`` (samples since the last :meth:`clear` only): the mean NIS of the
    taken updates, each clipped at ``gate``, against the upper ``1 − alpha`` point of
    χ²(3n)/n, and the share of gated updates against ``max_gated_share`` (the rule of the
    ``health`` column).  ``alpha = 0`` disables the test (always fits).  With
    ``baseline_s`` the window also keeps an exponential average of the clipped NIS (time
    constant ``baseline_s``, over the samples added with ``baseline=True``): the usual NIS.
    """

    def __init__(self, window_s: float, gate: float, alpha: float,
                 max_gated_share: float, baseline_s: float = math.inf) -> None:
        self.window_s = float(window_s)
        self.gate = float(gate) if np.isfinite(gate) else np.inf
        self.alpha = float(alpha)
        self.max_share = float(max_gated_share)
        self.rows: deque[tuple[float, float, bool]] = deque()
        self.sum_nis = 0.0
        self.n_taken = 0
        self.n_gated = 0
        self.t_last = -np.inf
        self.baseline_s = float(baseline_s)
        self.baseline = math.nan

    def clear(self) -> None:
        self.rows.clear()
        self.sum_nis, self.n_taken, self.n_gated = 0.0, 0, 0

    def add(self, t: float, nis: float, gated: bool, baseline: bool = False) -> None:
        """Add one sample (``nis`` NaN: no measurement, ignored); ``baseline``: it also enters
        the usual-NIS average."""
        dt = float(t) - self.t_last
        self.t_last = float(t)
        if self.alpha > 0 and np.isfinite(nis):
            v = 0.0 if gated else min(float(nis), self.gate)
            if baseline and not gated and math.isfinite(self.baseline_s):
                if not math.isfinite(self.baseline):
                    self.baseline = v
                elif dt > 0:
                    w = -math.expm1(-dt / self.baseline_s)
                    self.baseline += w * (v - self.baseline)
            self.rows.append((float(t), v, bool(gated)))
            self.sum_nis += v
            self.n_taken += int(not gated)
            self.n_gated += int(gated)
        while self.rows and self.rows[0][0] <= self.t_last - self.window_s:
            _, v, g = self.rows.popleft()
            self.sum_nis -= v
            self.n_taken -= int(not g)
            self.n_gated -= int(g)

    def fits(self, min_samples: int = 5, ratio: float = math.inf) -> bool:
        """Whether the window's innovations are inside their χ² band (and, with a finite
        ``ratio``, their mean within ``ratio`` times the usual NIS)."""
        if self.alpha <= 0:
            return True
        n = self.n_taken
        if n < min_samples:
            return False
        if self.n_gated > self.max_share * (n + self.n_gated):
            return False
        mean = self.sum_nis / n
        if math.isfinite(ratio) and math.isfinite(self.baseline) and mean > ratio * self.baseline:
            return False
        return mean <= float(chi2.ppf(1.0 - self.alpha, 3 * n)) / n


    def fails(self, ratio: float, both: bool = True) -> bool:
        """Whether the window's innovations show a failing model: more than the largest
        gated share, or a mean clipped NIS above both its χ² band and ``ratio`` times the
        usual NIS (the band alone when the usual NIS is not known yet; ``both=False``: above
        either, i.e. ``not fits(1, ratio)``).  With ``alpha`` 0 the
        model never fails; without samples (every update skipped) it is not shown to fit, and
        counts as failing (the earlier rule of the declaration test)."""
        if self.alpha <= 0:
            return False
        n = self.n_taken
        if n + self.n_gated == 0:
            return True
        if self.n_gated > self.max_share * (n + self.n_gated):
            return True
        if not both:
            return not self.fits(min_samples=1, ratio=ratio)
        mean = self.sum_nis / n
        limit = float(chi2.ppf(1.0 - self.alpha, 3 * n)) / n
        if math.isfinite(self.baseline):
            limit = max(limit, ratio * self.baseline)
        return mean > limit


#: Interval of the attitude differences of the rotation integral, s.
_TURN_STEP_S = 0.5


def _rotation_integral(inputs: FilterInputs, step_s: float = _TURN_STEP_S) -> np.ndarray:
    """Integral of the body rate up to each sample, rad (N,).

    The rate at sample ``k`` is the rotation angle between the attitude at ``k`` and the one
    ``step_s`` earlier, divided by the time between them (the mean rate over ``step_s``, a
    lower bound of it).  Per-sample differences (:func:`~.changes.body_rate`) would integrate
    the attitude noise: at 285 Hz, 0.05° of noise per sample reads as ~20°/s.
    """
    from scipy.spatial.transform import Rotation

    t = inputs.time_s
    dt = np.where(inputs.dt_s > 0, inputs.dt_s, 0.0)
    inc = np.where(np.isfinite(inputs.rates_rad_s[:, 0]), inputs.rates_rad_s[:, 0], 0.0)
    psi = np.cumsum(inc * dt)
    ang = np.column_stack([psi, inputs.pitch_rad, inputs.roll_rad])
    ok = np.all(np.isfinite(ang), axis=1)
    rate = np.zeros(len(t))
    if ok.sum() >= 2:
        rot = Rotation.from_euler("ZYX", np.where(ok[:, None], ang, 0.0))
        j = np.searchsorted(t, t - step_s, side="left")
        span = t - t[j]
        valid = ok & ok[j] & (span > 0)
        angle = (rot * rot[j].inv()).magnitude()
        rate[valid] = angle[valid] / span[valid]
    return np.cumsum(rate * dt)


def _turned_since(inputs: FilterInputs, window_s: float) -> np.ndarray:
    """Angle the carrier turned over the trailing ``window_s`` at each sample, rad (N,): the
    integral of the body rate over the window (:func:`_rotation_integral`)."""
    c = np.concatenate([[0.0], _rotation_integral(inputs)])
    t = inputs.time_s
    j = np.searchsorted(t, t - window_s, side="left")
    return c[1:] - c[j]


def _coefficients_converged(P: np.ndarray, qj_diag: np.ndarray, fraction: float) -> bool:
    """True when every permanent coefficient has ``σ_i / σ_jump,i < fraction``."""
    if not math.isfinite(fraction):
        return True
    r = np.diag(P)[PERMANENT] / qj_diag[PERMANENT]
    return bool(math.sqrt(float(np.max(r))) < fraction)


def _body_fixed(buf: list[tuple[np.ndarray, np.ndarray]], spread_max: float,
                drift_max: float, nav_ratio: float, min_rotation_deg: float) -> bool:
    """Is the window of pre-change residuals a constant offset in body axes?"""
    if not math.isfinite(spread_max):
        return True
    if len(buf) < 3:
        return False
    rb = np.array([b[0] for b in buf])
    at = np.array([b[1] for b in buf])
    rn = np.array([dcm_body_to_nav(a[0], a[1], a[2]) @ r for r, a in zip(rb, at, strict=True)])
    mb = np.linalg.norm(rb.mean(axis=0))
    h = len(rb) // 2
    drift = float(np.linalg.norm(rb[h:].mean(axis=0) - rb[:h].mean(axis=0)))
    sb = float(np.linalg.norm(rb.std(axis=0)))
    sn = float(np.linalg.norm(rn.std(axis=0)))
    sweep = float(np.degrees(np.max(np.abs(wrap_angle(at - at[-1])), axis=0)).max())
    ok = bool(sb <= spread_max * mb and drift <= drift_max * mb)
    if sweep >= min_rotation_deg:
        ok = ok and bool(sb <= nav_ratio * sn)
    return ok


# ------------------------------------------------------------------ record-level entry point
def estimate_switching(
    record: Any,
    method: ChangeMethod = ChangeMethod.SWITCHING,
    config: SwitchingConfig | None = None,
    *,
    event_times_s: tuple[float, ...] = (),
    site: SiteOverride | None = None,
    field_model: str = "auto",
    anomaly: object | None = None,
    axis_map: str | None = None,
    inputs: FilterInputs | None = None,
    progress: Callable[[float], None] | None = None,
    started: StartedFilter | None = None,
) -> tuple[pd.DataFrame, list[ChangeEvent]]:
    """Estimate heading over a record while following abrupt changes of the carrier field.

    Parameters
    ----------
    record : FlightRecord
    method : ChangeMethod
    config : SwitchingConfig, optional
    event_times_s : tuple of float
        Known change times, s (record time).  Required for ``KNOWN_TIME``; with any other
        method they are added as known events (covariance restoration at those times).
    site, field_model, anomaly, axis_map
        As for :func:`~.inputs.prepare_inputs`.
    inputs : FilterInputs, optional
        Prepared inputs (skips :func:`prepare_inputs`; for Monte Carlo loops).
    progress : callable, optional
    started : StartedFilter, optional
        See :func:`run_switching`.

    Returns
    -------
    frame : DataFrame
        Columns of :data:`~.api.OUTPUT_COLUMNS` (+ ``warmup``) plus ``change_prob``,
        ``structure`` and ``disturbed``.
    events : list of ChangeEvent
    """
    if inputs is None:
        inputs = prepare_inputs(record, site=site, field_model=field_model, anomaly=anomaly,
                                axis_map=axis_map)
    return estimate_changes(inputs, method, config, event_times_s, progress, started)


def estimate_changes(
    inputs: FilterInputs,
    method: ChangeMethod | str = ChangeMethod.SWITCHING,
    config: SwitchingConfig | None = None,
    event_times_s: tuple[float, ...] = (),
    progress: Callable[[float], None] | None = None,
    started: StartedFilter | None = None,
) -> tuple[pd.DataFrame, list[ChangeEvent]]:
    """:func:`estimate_switching` on prepared inputs.

    ``method`` is a :class:`ChangeMethod` or a method name of ``--filter``: ``switching``,
    ``cusum`` / ``ekf-cusum``, ``glr``, or ``anchored`` / ``ekf`` (the plain filter with
    covariance restoration at the known ``event_times_s``).
    """
    cfg = config or SwitchingConfig()
    name = method.value if isinstance(method, ChangeMethod) else str(method).lower()
    name = {"anchored": "known-time", "ekf": "known-time", "cusum": "ekf-cusum"}.get(name, name)
    m = ChangeMethod(name)
    if m is ChangeMethod.KNOWN_TIME and not event_times_s:
        raise ValueError("method known-time needs at least one event time (--event-time)")

    def follow(inp: FilterInputs) -> ChangeRun:
        if m is ChangeMethod.SWITCHING:
            return run_switching(inp, cfg, progress, started, event_times_s)
        if m is ChangeMethod.EKF_CUSUM:
            return run_cusum(inp, cfg, event_times_s, progress, started)
        if m is ChangeMethod.GLR:
            return run_glr(inp, cfg, event_times_s, progress, started)
        return run_known_time(inp, cfg, event_times_s, progress, started)

    factor = (block_factor(float(inputs.dt_s[1]), cfg.filter.max_update_rate_hz)
              if len(inputs) > 1 and started is None else 1)
    run = follow(inputs) if factor == 1 else _rate_limited(inputs, cfg, factor, follow)
    frame = estimate_frame(inputs, run.layout, run.x, run.sigma, run.nis, run.gated, run.warmup)
    frame["change_prob"] = run.change_prob
    frame["structure"] = run.structure.astype(int)
    frame["disturbed"] = run.disturbed.astype(bool)
    return frame, run.events


def _rate_limited(inputs: FilterInputs, cfg: SwitchingConfig, m: int,
                  follow: Callable[[FilterInputs], ChangeRun]) -> ChangeRun:
    """A change follower under the update-rate limit (``FilterConfig.max_update_rate_hz``):
    run on the causal block means of ``m`` rows and mapped back to every row as the plain
    filter's rows are (:func:`~.ratelimit.row_sources`, :func:`~.ratelimit.propagate_rows`).
    A change declared at a block is dated at the row that completes it (the first row whose
    samples it used)."""
    rows = row_sources(inputs, m)
    block_in = block_inputs(inputs, rows.blocks, m)
    engine = Engine(cfg.filter)
    _, out0 = engine.run(engine.initial_state(inputs), inputs, 0, 1)
    run = follow(block_in) if len(block_in) else None

    def blk(name: str) -> np.ndarray | None:
        return None if run is None else getattr(run, name)

    x, sigma = rows.carry(out0.x, out0.sigma, blk("x"), blk("sigma"), cfg.filter)
    nominal = (rows.carry(out0.x, out0.sigma, blk("nominal_x"), blk("nominal_sigma"),
                          cfg.filter)
               if run is not None and run.nominal_x is not None and run.nominal_sigma is not None
               else (x, sigma))
    events = []
    if run is not None:
        for e in run.events:
            k = min((int(e.index) + 1) * m - 1, len(inputs) - 1)
            events.append(replace(e, index=k, time_s=float(inputs.time_s[k])))
    return ChangeRun(
        cfg.filter.layout, x, sigma, rows.per_update(out0.nis, blk("nis")),
        rows.take(out0.gated, blk("gated")), rows.take(out0.warmup, blk("warmup")),
        rows.take(np.zeros(1), blk("change_prob")),
        rows.take(np.zeros(1, np.int8), blk("structure")),
        rows.take(np.zeros(1, bool), blk("disturbed")),
        events, nominal[0], nominal[1])


def events_path(estimate_path: Any) -> Any:
    """``EST.events.json`` beside an estimate file ``EST.csv`` / ``EST.parquet`` (a Path)."""
    from pathlib import Path

    p = Path(estimate_path)
    return p.with_name(p.with_suffix("").name + ".events.json")


def events_to_json(events: list[ChangeEvent], method: ChangeMethod | str) -> dict[str, Any]:
    """JSON-ready dictionary of an events list (the ``EST.events.json`` content).

    ``method`` is the change method or the ``--filter`` name that produced the events.
    """
    name = method.value if isinstance(method, ChangeMethod) else str(method)
    return {"method": name, "events": [e.to_dict() for e in events]}
