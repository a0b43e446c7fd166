"""Robust estimation: the filters around input cleaning, with restarts and health checks.

Pipeline of :func:`estimate_robust`::

    raw table ──clean_record──▶ cleaned record + FaultReport ──segments──▶ api.estimate per
    segment (restarted from the last healthy estimate) ──health checks──▶ one row per INPUT row

Input cleaning (:func:`~magheading.cleaning.clean_record`, the
:class:`~magheading.cleaning.FaultReport` and the decision on each kind of bad input) lives in
:mod:`magheading.cleaning`; its public names are re-exported here for existing callers.  The estimate starts at the first row where
both the magnetometer and the attitude are usable; rows before it get no estimate (NaN).

Filter health (:class:`HealthConfig`)
-------------------------------------
After each segment: estimates and σ finite, σ > 0, final covariance symmetric and positive
definite (Cholesky).  Divergence: a run test on the NIS — means of the gate-clipped NIS over
windows of ``nis_window_s`` outside the start window; two consecutive windows above the upper
bound ``max(χ²_{1−α}(m·n)/n, nis_limit_factor·m)`` (m = 3 measurement dimensions, n samples)
declare divergence at the first of them.  The clean anchored filter on the bundled S-turn flights
runs at window means of 3–20 (its NIS is not χ²(3)), hence the default factor 10.  Recovery: the
segment is cut at the start of the failing windows and restarted there with the priors taken from
the last healthy estimate (heading re-derived from the magnetometer with those coefficients) and
the coefficient covariance re-inflated to the configured prior σ.  Everything is reported.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, cast

import numpy as np
import pandas as pd
from scipy.stats import chi2

from .cleaning import (
    CleanConfig,
    DataFault,
    FaultEvent,
    FaultReport,
    clean_record,
    true_runs,
)
from .record import FlightRecord, RecordError

__all__ = [
    # input cleaning, re-exported from magheading.cleaning for existing callers
    "DataFault",
    "CleanConfig",
    "FaultEvent",
    "FaultReport",
    "clean_record",
    # filter health and restarts
    "HealthConfig",
    "Restart",
    "nis_run_test",
    "covariance_healthy",
    "estimate_robust",
]

_MAG = ["mag_x_nT", "mag_y_nT", "mag_z_nT"]


@dataclass(frozen=True)
class HealthConfig:
    """Divergence detection and recovery of :func:`estimate_robust`."""

    nis_window_s: float = 10.0
    nis_alpha: float = 1e-3
    nis_limit_factor: float = 6.0
    consecutive_windows: int = 2
    max_restarts: int = 5
    restart_heading_sigma_deg: float = 5.0
    restart_start_window_s: float = 30.0
    coefficient_inflation: float = 3.0
    induced_sigma_floor: float = 0.003
    permanent_sigma_floor_nT: float = 50.0
    min_segment_s: float = 5.0
    continue_across_interruptions: bool = True

    def __post_init__(self) -> None:
        if not (self.nis_window_s > 0 and 0 < self.nis_alpha < 1 and self.nis_limit_factor > 0):
            raise ValueError("HealthConfig: nis_window_s > 0, 0 < nis_alpha < 1, factor > 0")
        if self.consecutive_windows < 1 or self.max_restarts < 0:
            raise ValueError("HealthConfig: consecutive_windows >= 1, max_restarts >= 0")


@dataclass(frozen=True)
class Restart:
    """A restart of the estimator at an input row, with the reason."""

    row: int
    time_s: float
    reason: DataFault
    heading_sigma0_deg: float
    continued: bool = False


def nis_run_test(
    nis: np.ndarray, time_s: np.ndarray, usable: np.ndarray, gate: float,
    config: HealthConfig | None = None, dof: int = 3,
) -> int | None:
    """First row of a divergence found by the windowed NIS run test, or ``None``.

    Parameters
    ----------
    nis : ndarray (N,)
        Normalized innovation squared per sample (NaN: no measurement).
    time_s : ndarray (N,)
    usable : ndarray (N,) bool
        Rows that take part (e.g. outside the start window).
    gate : float
        Each NIS is clipped at this value, so isolated outliers weigh at most one gate.
    config : HealthConfig, optional
    dof : int
        Measurement dimension.
    """
    cfg = config or HealthConfig()
    ok = usable & np.isfinite(nis)
    idx = np.flatnonzero(ok)
    if idx.size == 0:
        return None
    clipped = np.minimum(nis, gate if np.isfinite(gate) else np.inf)
    win = np.floor((time_s - time_s[idx[0]]) / cfg.nis_window_s).astype(int)
    bad_run = 0
    first_bad: int | None = None
    for w in np.unique(win[idx]):
        rows = idx[win[idx] == w]
        n = rows.size
        if n < 5:
            continue
        bound = max(float(chi2.ppf(1 - cfg.nis_alpha, dof * n)) / n, cfg.nis_limit_factor * dof)
        if float(np.mean(clipped[rows])) > bound:
            if bad_run == 0:
                first_bad = int(rows[0])
            bad_run += 1
            if bad_run >= cfg.consecutive_windows:
                return first_bad
        else:
            bad_run = 0
    return None


def covariance_healthy(P: np.ndarray, rtol: float = 1e-8) -> tuple[bool, str]:
    """Whether ``P`` is finite, symmetric (to ``rtol``) and positive definite (Cholesky)."""
    P = np.asarray(P, float)
    if not np.all(np.isfinite(P)):
        return False, "covariance has non-finite entries"
    scale = float(np.max(np.abs(np.diag(P)))) or 1.0
    asym = float(np.max(np.abs(P - P.T))) / scale
    if asym > rtol:
        return False, f"covariance asymmetric (relative {asym:.2g})"
    d = np.sqrt(np.maximum(np.diag(P), 1e-300))
    try:
        np.linalg.cholesky(P / np.outer(d, d))
    except np.linalg.LinAlgError:
        return False, "covariance not positive definite"
    return True, "ok"


def _restart_config(base: Any, row: pd.Series, health: HealthConfig, full_inflate: bool) -> Any:
    from .record import COEFF_NAMES

    induced = tuple(float(row[c]) for c in COEFF_NAMES)
    perm = (float(row["P_nT"]), float(row["Q_nT"]), float(row["R_nT"]))
    if not all(np.isfinite(induced + perm)):
        return replace(base, start_window_s=min(base.start_window_s,
                                                health.restart_start_window_s))
    if full_inflate:
        ind_s, perm_s = base.induced_sigma0, base.permanent_sigma0_nT
    else:
        ind_s = max(health.induced_sigma_floor, health.coefficient_inflation * float(
            np.nanmax([row[f"{c}_sigma"] for c in COEFF_NAMES])))
        perm_s = max(health.permanent_sigma_floor_nT, health.coefficient_inflation * float(
            np.nanmax([row[f"{c}_sigma"] for c in ("P_nT", "Q_nT", "R_nT")])))
        ind_s = min(ind_s, base.induced_sigma0)
        perm_s = min(perm_s, base.permanent_sigma0_nT)
    return replace(base, induced_prior=induced, permanent_prior_nT=perm, induced_sigma0=ind_s,
                   permanent_sigma0_nT=perm_s,
                   heading_sigma0_deg=min(base.heading_sigma0_deg,
                                          health.restart_heading_sigma_deg),
                   start_window_s=min(base.start_window_s, health.restart_start_window_s))


def _hard_iron_from_innovation(
    data: pd.DataFrame, healthy: int, cut: int, row: pd.Series, samples: int = 10,
) -> tuple[float, float, float] | None:
    """Permanent field that explains the measurements just after ``cut`` with the heading
    propagated by the heading-rate input from the last healthy row ``healthy`` (whose estimate is
    ``row``): the divergence is attributed to a change of the permanent field (payload release,
    equipment switched on), the common case; the heading stays continuous across the restart."""
    from .frames import body_field
    from .record import COEFF_NAMES

    if "yaw_rate_dps" in data:
        rate = np.radians(data["yaw_rate_dps"].to_numpy(float))
        t = data["time_s"].to_numpy(float)
        step = np.r_[0.0, rate[1:] * np.diff(t)]
    elif "ins_yaw_deg" in data:
        step = np.r_[0.0, np.diff(np.unwrap(np.radians(data["ins_yaw_deg"].to_numpy(float))))]
    else:
        return None
    step = np.where(np.isfinite(step), step, 0.0)
    end = min(cut + samples, len(data))
    psi = np.radians(float(row["heading_mag_deg"])) + np.cumsum(step[healthy + 1: end])
    psi = psi[cut - healthy - 1:]
    sl = slice(cut, end)
    z = data[_MAG].to_numpy(float)[sl]
    ok = np.all(np.isfinite(z), axis=1)
    if psi.size != z.shape[0] or not ok.any():
        return None
    A = np.array([float(row[c]) for c in COEFF_NAMES]).reshape(3, 3)
    H = body_field(psi, np.radians(data["pitch_deg"].to_numpy(float)[sl]),
                   np.radians(data["roll_deg"].to_numpy(float)[sl]), float(row["field_nT"]),
                   np.radians(float(row["inclination_deg"])))
    p = np.mean((z - H @ (np.eye(3) + A).T)[ok], axis=0)
    return (float(p[0]), float(p[1]), float(p[2])) if np.all(np.isfinite(p)) else None


def _slice_inputs(inputs: Any, s: int, e: int) -> Any:
    """Rows ``s:e`` of a :class:`~magheading.estimation.inputs.FilterInputs`."""
    from .estimation.inputs import FieldPrior, FilterInputs

    pr = inputs.prior
    prior = FieldPrior(pr.declination_rad[s:e], pr.inclination_rad[s:e], pr.total_nT[s:e],
                       pr.model)
    return FilterInputs(
        time_s=inputs.time_s[s:e], dt_s=inputs.dt_s[s:e].copy(),
        mag_nT=np.ascontiguousarray(inputs.mag_nT[s:e]),
        pitch_rad=np.ascontiguousarray(inputs.pitch_rad[s:e]),
        roll_rad=np.ascontiguousarray(inputs.roll_rad[s:e]),
        rates_rad_s=np.ascontiguousarray(inputs.rates_rad_s[s:e]).copy(),
        increments=np.ascontiguousarray(inputs.increments[s:e]).copy(), prior=prior,
        ins_yaw_rad=None if inputs.ins_yaw_rad is None else inputs.ins_yaw_rad[s:e],
        notes=inputs.notes)


def jacobian_attitude(inputs: Any, config: Any) -> np.ndarray:
    """Attitude inputs of the Jacobians over a whole log, computed as the batch filter does
    (:func:`magheading.estimation.ekf.jacobian_attitude` when the estimator has it)."""
    from .estimation import ekf

    dt = inputs.dt_s
    dt_med = float(np.median(dt[1:])) if dt.size > 1 else 0.0
    if hasattr(ekf, "jacobian_attitude"):
        return np.ascontiguousarray(ekf.jacobian_attitude(inputs.pitch_rad, inputs.roll_rad,
                                                          config, dt_med))
    return ekf.smoothed_attitude(inputs.pitch_rad, inputs.roll_rad,
                                 config.jacobian_attitude_samples(dt_med),
                                 np.radians(config.attitude_noise_deg))


def _heading_from_measurements(inputs: Any, x: np.ndarray, samples: int) -> float | None:
    """Heading at the first row from the first ``samples`` usable measurements, compensated
    with the coefficients of ``x`` (median of the per-sample headings, so a spike among them
    does not move it), or ``None`` when there is no usable measurement nearby."""
    from .estimation.batch import cumulative_offsets
    from .estimation.layout import INDUCED, PERMANENT
    from .frames import tilt_compensated_heading, wrap_angle

    ok = np.flatnonzero(np.all(np.isfinite(inputs.mag_nT), axis=1))[:samples]
    if ok.size == 0:
        return None
    A = x[INDUCED].reshape(3, 3)
    corrected = np.linalg.solve(np.eye(3) + A, (inputs.mag_nT[ok] - x[PERMANENT]).T).T
    psi = tilt_compensated_heading(corrected, inputs.pitch_rad[ok], inputs.roll_rad[ok])
    cum, _ = cumulative_offsets(inputs.rates_rad_s, inputs.dt_s, inputs.increments, 0)
    psi0 = wrap_angle(psi - cum[ok, 0])
    ref = psi0[0]
    return float(wrap_angle(ref + np.median(wrap_angle(psi0 - ref))))


def _continue_filter(inputs: Any, att_jac: np.ndarray, state: Any, config: Any,
                     heading_sigma_deg: float, reset_heading: bool) -> Any:
    """Carry a healthy filter state across an interruption (gap, clock reset, outage, freeze).

    The carrier coefficients, inclination and field do not change because the logger stopped,
    so their estimates and covariance are kept (with the process noise of the elapsed time).
    After a measurement outage the heading propagated through it with the heading-rate input
    is kept as it is.  After a gap, a clock reset or a frozen INS (``reset_heading``) the
    propagation is unverified: the heading-rate input of the first row is not used, the
    heading is re-derived from the first measurements with the current coefficients,
    decorrelated from the rest of the state and given the variance ``heading_sigma_deg``².
    """
    from .estimation.ekf import FilterResult, FilterState
    from .estimation.kalman import run_sequence
    from .estimation.layout import HEADING

    lay = config.layout
    x, P, x_lin = state.x.copy(), state.P.copy(), state.x_lin.copy()
    if reset_heading:
        psi0 = _heading_from_measurements(inputs, x, max(config.init_samples, 1))
        if psi0 is not None:
            x[HEADING] = psi0
            x_lin[HEADING] = psi0
        P[HEADING, :] = 0.0
        P[:, HEADING] = 0.0
        P[HEADING, HEADING] = np.radians(heading_sigma_deg) ** 2
        inputs.rates_rad_s[0, 0] = 0.0
        inputs.increments[0, 0] = 0.0
    N, n = len(inputs), lay.size
    out_x, out_s = np.empty((N, n)), np.empty((N, n))
    out_nis, out_g = np.empty(N), np.zeros(N, dtype=np.bool_)
    run_sequence(x, P, x_lin, inputs.mag_nT, inputs.pitch_rad, inputs.roll_rad,
                 np.ascontiguousarray(att_jac), inputs.rates_rad_s, inputs.dt_s,
                 inputs.increments, config.q_rate, config.mag_noise_nT**2, config.att_var,
                 np.zeros((3, 3)), lay.bias_index, lay.lag_index, config.gate, int(state.mode),
                 out_x, out_s, out_nis, out_g, config.max_consecutive_gated)
    final = FilterState(x, P, x_lin, int(state.mode), N, int(out_g.sum()))
    return FilterResult(lay, out_x, out_s, out_nis, out_g, np.zeros(N, bool), final,
                        ("continued from the previous segment",))


def _dead_reckon_gaps(frame: pd.DataFrame, data: pd.DataFrame, rw_deg_rts: float) -> pd.DataFrame:
    """Fill rows without a heading (fixed-coefficient baselines have no memory: a NaN
    magnetometer sample gives no heading) by propagating the last heading with the heading-rate
    input; σ grows as a random walk of ``rw_deg_rts`` °/√s plus 0.01°/s of rate integration."""
    h = frame["heading_mag_deg"].to_numpy(float).copy()
    bad = ~np.isfinite(h)
    if not bad.any() or bad.all():
        return frame
    t = data["time_s"].to_numpy(float)
    if "yaw_rate_dps" in data:
        step = np.r_[0.0, data["yaw_rate_dps"].to_numpy(float)[1:] * np.diff(t)]
    else:
        step = np.r_[0.0, np.degrees(np.diff(np.unwrap(np.radians(
            data["ins_yaw_deg"].to_numpy(float)))))]
    step = np.where(np.isfinite(step), step, 0.0)
    sig = frame["heading_mag_sigma_deg"].to_numpy(float).copy()
    out = frame.copy()
    for a, b in true_runs(bad):
        src = a - 1 if a > 0 else b + 1  # before the first good row: propagate backwards
        if src >= len(h) or not np.isfinite(h[src]):
            continue
        if a > 0:
            cum = np.cumsum(step[a: b + 1])
            el = t[a: b + 1] - t[src]
        else:
            cum = -np.cumsum(step[a + 1: b + 2][::-1])[::-1]
            el = t[src] - t[a: b + 1]
        h[a: b + 1] = (h[src] + cum) % 360.0
        sig[a: b + 1] = np.hypot(sig[src], rw_deg_rts * np.sqrt(el)) + 0.1 * np.abs(el) / 10.0
    out["heading_mag_deg"] = h
    out["heading_mag_sigma_deg"] = sig
    if "heading_deg" in out and "declination_deg" in out:
        out["heading_deg"] = (h + out["declination_deg"].to_numpy(float)) % 360.0
    return out


def _nan_frame(columns: list[str], n: int) -> pd.DataFrame:
    return pd.DataFrame({c: np.full(n, np.nan) for c in columns})


def estimate_robust(
    record: FlightRecord | pd.DataFrame,
    options: Any = None,
    *,
    clean: CleanConfig | None = None,
    health: HealthConfig | None = None,
) -> tuple[pd.DataFrame, FaultReport]:
    """Clean the input, estimate with restarts and health checks; one output row per input row.

    Parameters
    ----------
    record : FlightRecord or DataFrame
    options : EstimateOptions, optional
        Passed to :func:`magheading.estimation.api.estimate` (the filter config is adapted at
        restarts).
    clean : CleanConfig, optional
    health : HealthConfig, optional

    Returns
    -------
    frame : DataFrame
        The estimator's output columns for every INPUT row (same order) plus ``input_row``,
        ``input_time_s``, ``segment``, ``restart`` (first row after a restart), ``used``
        (the row's own measurement reached the filter) and ``fault`` (comma-separated kinds,
        empty when none).
    report : FaultReport
    """
    from .estimation.api import (
        EstimateOptions,
        EstimateOutput,
        EstimatorKind,
        estimate,
        estimate_frame,
    )
    from .estimation.ekf import FilterKind
    from .estimation.inputs import prepare_inputs
    from .estimation.kalman import MODE_ANCHORED, MODE_EKF

    opt = options or EstimateOptions()
    hcfg = health or HealthConfig()
    cleaned, rep = clean_record(record, clean)
    data = cleaned.data
    t = data["time_s"].to_numpy(float)
    n = len(data)
    good = np.all(np.isfinite(data[_MAG].to_numpy(float)), axis=1)
    if not good.any():
        raise RecordError(f"{cleaned.meta.get('source')}: {rep.unusable_summary()}")
    med = float(np.median(np.diff(t)))
    min_rows = max(2, int(round(hcfg.min_segment_s / med)))
    # segment starts: first usable row, then the boundaries (moved to the next usable row)
    starts: list[tuple[int, DataFault | None]] = [(int(np.argmax(good)), None)]
    for b, kind in rep.boundaries:
        nxt = b + int(np.argmax(good[b:])) if good[b:].any() else n
        if nxt < n - min_rows and nxt - starts[-1][0] >= min_rows:
            starts.append((nxt, kind))
    filtered = opt.kind in (EstimatorKind.ANCHORED, EstimatorKind.EKF)
    pieces: list[tuple[int, pd.DataFrame]] = []
    seg_id = np.full(n, -1)
    restart_rows: list[int] = []
    queue = list(starts)
    k = 0
    n_div = 0
    base_cfg = opt.config
    t_in = (record.data if isinstance(record, FlightRecord) else record)["time_s"].to_numpy(float)
    last_result: Any = None  # filter result of the previous, untruncated segment
    full_inputs: Any = None
    full_att: Any = None
    while k < len(queue):
        s, why = queue[k]
        e = queue[k + 1][0] if k + 1 < len(queue) else n
        cfg = base_cfg
        truncated = False
        if why is not None and pieces:
            prev = pieces[-1][1]
            ok_rows = prev[np.isfinite(prev["heading_mag_deg"])]
            if len(ok_rows):
                last_row = ok_rows.iloc[-1]
                cfg = _restart_config(base_cfg, last_row, hcfg,
                                      full_inflate=why is DataFault.DIVERGENCE)
                if why is DataFault.DIVERGENCE:
                    healthy = pieces[-1][0] + int(ok_rows.index[-1])
                    p_new = _hard_iron_from_innovation(data, healthy, s, last_row)
                    if p_new is not None:
                        cfg = replace(cfg, permanent_prior_nT=p_new,
                                      induced_sigma0=max(hcfg.induced_sigma_floor,
                                                         0.1 * base_cfg.induced_sigma0))
            restart_rows.append(s)
            rep.restarts.append(Restart(int(rep.kept_rows[s]), float(t[s]), why,
                                        float(cfg.heading_sigma0_deg)))
        sub = FlightRecord(data.iloc[s:e].reset_index(drop=True), dict(cleaned.meta))
        warm = (why is not None and why is not DataFault.DIVERGENCE and last_result is not None
                and hcfg.continue_across_interruptions)
        if warm:
            fine_prev, _ = covariance_healthy(last_result.final_state.P)
            want_mode = MODE_ANCHORED if opt.kind is EstimatorKind.ANCHORED else MODE_EKF
            warm = fine_prev and int(last_result.final_state.mode) == want_mode
        try:
            if warm:
                if full_inputs is None:
                    full_inputs = prepare_inputs(cleaned, site=opt.site,
                                                 field_model=opt.field_model,
                                                 anomaly=opt.anomaly, axis_map=opt.axis_map)
                    full_att = jacobian_attitude(full_inputs, base_cfg)
                kcfg = replace(base_cfg, kind=FilterKind.ANCHORED
                               if opt.kind is EstimatorKind.ANCHORED else FilterKind.EKF)
                seg_in = _slice_inputs(full_inputs, s, e)
                reset = why is not DataFault.MISSING_MAG
                res_w = _continue_filter(seg_in, full_att[s:e], last_result.final_state, kcfg,
                                         hcfg.restart_heading_sigma_deg, reset)
                frame = estimate_frame(seg_in, kcfg.layout, res_w.x, res_w.sigma, res_w.nis,
                                       res_w.gated, res_w.warmup)
                out = EstimateOutput(frame, {}, seg_in, res_w)
                sig0 = hcfg.restart_heading_sigma_deg if reset else float(
                    np.degrees(np.sqrt(last_result.final_state.P[0, 0])))
                rep.restarts[-1] = replace(cast(Restart, rep.restarts[-1]), continued=True,
                                           heading_sigma0_deg=sig0)
            else:
                out = estimate(sub, replace(opt, config=cfg))
                frame = out.frame
        except (ValueError, np.linalg.LinAlgError) as exc:
            rep.health.append(f"segment rows {s}-{e - 1} failed: {exc}")
            rep.events.append(FaultEvent(DataFault.SEGMENT_FAILED, int(rep.kept_rows[s]),
                                         int(rep.kept_rows[e - 1]), e - s, float(t[s]),
                                         "outputs NaN"))
            frame = _nan_frame(list(pieces[0][1].columns) if pieces else ["heading_mag_deg"],
                               e - s)
            out = None
        if out is not None and out.result is not None:
            res = out.result
            fine, why_p = covariance_healthy(res.final_state.P)
            finite = np.all(np.isfinite(res.x)) and np.all(np.isfinite(res.sigma))
            if not (fine and finite):
                msg = why_p if not fine else "non-finite estimate or sigma"
                rep.health.append(f"segment rows {s}-{e - 1}: {msg}")
                rep.events.append(FaultEvent(DataFault.UNHEALTHY_COVARIANCE,
                                             int(rep.kept_rows[s]), int(rep.kept_rows[e - 1]),
                                             e - s, float(t[s]), "reported"))
            usable = ~res.warmup.astype(bool)
            div = nis_run_test(res.nis, t[s:e], usable, cfg.gate, hcfg)
            if div is not None and n_div < hcfg.max_restarts and e - (s + div) >= min_rows \
                    and div >= 1:
                n_div += 1
                cut = s + div
                rep.events.append(FaultEvent(DataFault.DIVERGENCE, int(rep.kept_rows[cut]),
                                             int(rep.kept_rows[cut]), 1, float(t[cut]),
                                             "NIS run test failed: restarted from the last "
                                             "healthy estimate with inflated covariance"))
                frame = frame.iloc[:div].reset_index(drop=True)
                queue.insert(k + 1, (cut, DataFault.DIVERGENCE))
                e = cut
                truncated = True
            elif div is not None:
                rep.health.append(f"NIS run test failed at row {int(rep.kept_rows[s + div])} "
                                  "but no restart was possible (limit or end of log)")
        if filtered and out is not None:
            g = frame["gated"].to_numpy(bool) & good[s:e]
            add_rows = rep.kept_rows[s:e][g]
            for a, b in true_runs(np.isin(np.arange(rep.n_input), add_rows)):
                rep.events.append(FaultEvent(DataFault.GATED, a, b, b - a + 1,
                                             float(t_in[a]), "innovation gated"))
        last_result = out.result if (out is not None and not truncated) else None
        if not filtered and out is not None:
            frame = _dead_reckon_gaps(frame, data.iloc[s:e].reset_index(drop=True),
                                      base_cfg.heading_rw_deg_rts)
        pieces.append((s, frame))
        seg_id[s:e] = len(pieces) - 1
        k += 1
    parts = [fr.set_axis(np.arange(s, s + len(fr))) for s, fr in pieces]
    full = pd.concat(parts).reindex(np.arange(n))
    full["time_s"] = t
    for c in ("gated", "warmup"):
        if c in full:
            full[c] = full[c].fillna(False).astype(bool)
    rmap = rep.row_map
    valid = rmap >= 0
    out_frame = full.iloc[np.where(valid, rmap, 0)].reset_index(drop=True)
    if (~valid).any():
        for c in out_frame.columns:
            if out_frame[c].dtype == bool:
                out_frame.loc[~valid, c] = False
            else:
                out_frame[c] = out_frame[c].astype(float)
                out_frame.loc[~valid, c] = np.nan
    out_frame.insert(0, "input_row", np.arange(rep.n_input))
    out_frame.insert(1, "input_time_s", t_in)
    seg = np.where(valid, seg_id[np.where(valid, rmap, 0)], -1)
    out_frame["segment"] = seg
    restart = np.zeros(rep.n_input, bool)
    for r in restart_rows:
        restart[rep.kept_rows[r]] = True
    out_frame["restart"] = restart
    used = np.zeros(rep.n_input, bool)
    used[rep.kept_rows] = good
    out_frame["used"] = used
    labels: list[list[str]] = [[] for _ in range(rep.n_input)]
    for ev in rep.events:
        if ev.kind in (DataFault.DIVERGENCE,):
            labels[ev.first_row].append(ev.kind.value)
            continue
        for r in range(ev.first_row, ev.last_row + 1):
            labels[r].append(ev.kind.value)
    out_frame["fault"] = [",".join(sorted(set(x))) for x in labels]
    rep.events.sort(key=lambda ev: (ev.first_row, ev.kind.value))
    return out_frame, rep
