"""The robust, causal estimation pipeline that ``magheading estimate`` runs.

::

    raw table ──clean_record──▶ cleaned record + FaultReport ──segments──▶ one engine state
    carried across interruptions, restarted after a divergence ──▶ one row per INPUT row

* **Cleaning** (:mod:`magheading.cleaning`): NaN blocks, leading/trailing NaN attitude,
  duplicated or non-increasing timestamps, gaps, spikes, frozen attitude, saturated or dead
  axes are handled, counted in the report and flagged per row (column ``fault``).  Rows without
  a usable estimate yet (before the first row with both magnetometer and attitude) are NaN.
* **Segments**: the log is cut where the heading propagation cannot be trusted (gaps, clock
  resets, frozen INS, long outages).  With a filter the engine state carries across the cut
  (coefficients, inclination and field do not change because the logger stopped); after a gap,
  a reset or a freeze the heading is re-derived from the first usable measurement with the
  current coefficients and given ``restart_heading_sigma_deg``.
* **Health** (:mod:`magheading.analysis.health`): after each segment the covariance is checked
  and the windowed NIS run test looks for a divergence.  **Causal recovery**: a divergence is
  acted on at the row where the test declares it (the last row of the confirming window); rows
  up to there are kept exactly as the filter produced them, and the filter restarts at the next
  row from the last healthy estimate (before the failing windows), with the coefficient
  covariance re-inflated and the hard iron re-derived from that row's measurement.  No output
  row is ever rewritten: hindsight is the smoother's job (``magheading calibrate``).
* Fixed-coefficient baselines (``swing``, ``batch``) fit whole segments (not online); rows
  without a magnetometer sample are dead-reckoned with the heading-rate input.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import pandas as pd

from .analysis.health import (
    Health,
    HealthConfig,
    RowHealthConfig,
    covariance_healthy,
    local_field_sigma_deg,
    nis_run_test,
    row_health,
)
from .cleaning import CleanConfig, DataFault, FaultEvent, FaultReport, clean_record, true_runs
from .estimation.changes import events_summary
from .record import COEFF_NAMES, FlightRecord, RecordError

__all__ = ["Restart", "PipelineResult", "estimate_robust", "health_verdict"]

_MAG = ["mag_x_nT", "mag_y_nT", "mag_z_nT"]


@dataclass(frozen=True)
class Restart:
    """A restart of the estimator at an input row, with the reason."""

    row: int
    time_s: float
    reason: DataFault
    heading_sigma0_deg: float
    continued: bool = False


@dataclass(frozen=True)
class PipelineResult:
    """Output of :func:`estimate_robust`.

    ``frame``: the estimator's output columns for every INPUT row (same order) plus
    ``input_row``, ``input_time_s``, ``segment``, ``restart`` (first row after a restart),
    ``used`` (the row's own measurement reached the estimator), ``fault`` (comma-separated
    :class:`~magheading.cleaning.DataFault` values, empty when none), ``health`` (ok /
    degraded / lost, :func:`~magheading.analysis.health.row_health`) and ``sigma_inflation``
    (the factor already applied to every σ column when the innovations say the model does not
    fit).  ``summary``: counts and
    final values (JSON-ready).  ``events``: carrier-field changes declared or given.
    """

    frame: pd.DataFrame
    summary: dict[str, Any]
    report: FaultReport
    events: list[Any] = field(default_factory=list)


def _restart_config(base: Any, row: pd.Series, health: HealthConfig, full_inflate: bool) -> Any:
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


def _heading_steps(data: pd.DataFrame) -> np.ndarray | None:
    """Heading increments into each row from the rate input (rad), or None."""
    if "yaw_rate_dps" in data:
        rate = np.radians(data["yaw_rate_dps"].to_numpy(float))
        step = np.r_[0.0, rate[1:] * np.diff(data["time_s"].to_numpy(float))]
    elif "ins_yaw_deg" in data:
        step = np.r_[0.0, np.diff(np.unwrap(np.radians(data["ins_yaw_deg"].to_numpy(float))))]
    else:
        return None
    return np.where(np.isfinite(step), step, 0.0)


def _hard_iron_at(data: pd.DataFrame, healthy: int, start: int,
                  row: pd.Series) -> tuple[float, float, float] | None:
    """Permanent field that explains the measurement at ``start`` with the heading propagated
    by the rate input from the last healthy row ``healthy`` (whose estimate is ``row``).

    The divergence is attributed to a change of the permanent field (payload release, equipment
    switched on), the common case; the heading stays continuous across the restart.  Only the
    restart row's own sample is used (causal)."""
    from .frames import body_field

    step = _heading_steps(data)
    if step is None or start <= healthy or start >= len(data):
        return None
    z = data[_MAG].to_numpy(float)[start]
    if not np.all(np.isfinite(z)):
        return None
    psi = np.radians(float(row["heading_mag_deg"])) + float(np.sum(step[healthy + 1: start + 1]))
    A = np.array([float(row[c]) for c in COEFF_NAMES]).reshape(3, 3)
    H = body_field(np.array([psi]), np.radians(data["pitch_deg"].to_numpy(float)[start:start + 1]),
                   np.radians(data["roll_deg"].to_numpy(float)[start:start + 1]),
                   float(row["field_nT"]), np.radians(float(row["inclination_deg"])))
    p = z - (H @ (np.eye(3) + A).T)[0]
    return (float(p[0]), float(p[1]), float(p[2])) if np.all(np.isfinite(p)) else None


def _propagated_heading_sigma_deg(data: pd.DataFrame, healthy: int, start: int,
                                  row: pd.Series, config: Any, cap_deg: float) -> float:
    """σ of the heading carried by the rate input from the last healthy row ``healthy``
    (estimate ``row``) to ``start``, deg: the row's σ grown by the filter's own heading process
    noise over the interval (``heading_rw_deg_rts`` per √s, ``heading_turn_rw_deg_rtdeg`` per
    √deg turned); at most ``cap_deg``.

    This is the σ of the heading from which :func:`_hard_iron_at` solves the new permanent
    field, so the restart prior says what the restart assumes: the heading was carried over
    the divergence, the permanent field changed."""
    from .estimation.layout import HEADING

    step = _heading_steps(data)
    sig0 = float(row.get("heading_mag_sigma_deg", np.nan))
    if step is None or not np.isfinite(sig0):
        return cap_deg
    t = data["time_s"].to_numpy(float)
    turned_rad = float(np.sum(np.abs(step[healthy + 1:start + 1])))
    var = (np.radians(sig0) ** 2 + config.q_rate[HEADING] * max(float(t[start] - t[healthy]), 0.0)
           + config.heading_turn_q * turned_rad)
    return float(min(np.degrees(np.sqrt(var)), cap_deg))


def _heading_from_first_measurement(inputs: Any, x: np.ndarray) -> float | None:
    """Heading at the first row of ``inputs`` from its first usable measurement, compensated
    with the coefficients of ``x`` and carried back by the rate input (None without one)."""
    from .estimation.layout import INDUCED, PERMANENT
    from .estimation.start import heading_from_measurements

    ok = np.flatnonzero(np.all(np.isfinite(inputs.mag_nT), axis=1)
                        & np.isfinite(inputs.pitch_rad) & np.isfinite(inputs.roll_rad))
    if ok.size == 0:
        return None
    return heading_from_measurements(inputs, x[INDUCED].reshape(3, 3), x[PERMANENT], ok[:1])


def _continue(engine: Any, state: Any, inputs: Any, heading_sigma_deg: float,
              reset_heading: bool) -> tuple[Any, Any]:
    """Carry an engine state across an interruption (gap, clock reset, outage, freeze).

    After a measurement outage the heading propagated through it is kept as it is.  After a
    gap, a clock reset or a frozen INS (``reset_heading``) the propagation is unverified: the
    rate input of the first row is not used, and the heading is re-derived from the first usable
    measurement with the current coefficients, decorrelated from the rest of the state and
    given the variance ``heading_sigma_deg``².
    """
    from .estimation.layout import HEADING

    st = state.copy()
    if reset_heading:
        psi0 = _heading_from_first_measurement(inputs, st.x)
        if psi0 is not None:
            st.x[HEADING] = psi0
            st.x_lin[HEADING] = psi0
        st.P[HEADING, :] = 0.0
        st.P[:, HEADING] = 0.0
        st.P[HEADING, HEADING] = np.radians(heading_sigma_deg) ** 2
        inputs.rates_rad_s[0, 0] = 0.0
        inputs.increments[0, 0] = 0.0
    # through the update-rate limit (FilterConfig.max_update_rate_hz), as estimate runs
    from .estimation.ratelimit import BlockStream

    stream = BlockStream(engine, st, start_of_log=False)
    out = stream.run_into(inputs)
    return stream.state, out


def _dead_reckon_gaps(frame: pd.DataFrame, data: pd.DataFrame, rw_deg_rts: float) -> pd.DataFrame:
    """Fill rows without a heading (fixed-coefficient baselines have no memory: a NaN
    magnetometer sample gives no heading) by propagating the last heading with the heading-rate
    input; σ grows as a random walk of ``rw_deg_rts`` °/√s plus 0.01°/s of rate integration."""
    h = frame["heading_mag_deg"].to_numpy(float).copy()
    bad = ~np.isfinite(h)
    step = _heading_steps(data)
    if not bad.any() or bad.all() or step is None:
        return frame
    step = np.degrees(step)
    t = data["time_s"].to_numpy(float)
    sig = frame["heading_mag_sigma_deg"].to_numpy(float).copy()
    out = frame.copy()
    for a, b in true_runs(bad):
        if a == 0:
            continue  # nothing before to propagate from (causal: never backwards)
        src = a - 1
        if not np.isfinite(h[src]):
            continue
        cum = np.cumsum(step[a: b + 1])
        el = t[a: b + 1] - t[src]
        h[a: b + 1] = (h[src] + cum) % 360.0
        sig[a: b + 1] = np.hypot(sig[src], rw_deg_rts * np.sqrt(el)) + 0.1 * np.abs(el) / 10.0
    out["heading_mag_deg"] = h
    out["heading_mag_sigma_deg"] = sig
    if "heading_deg" in out and "declination_deg" in out:
        out["heading_deg"] = (h + out["declination_deg"].to_numpy(float)) % 360.0
    return out


def _nan_frame(columns: list[str], n: int) -> pd.DataFrame:
    return pd.DataFrame({c: np.full(n, np.nan) for c in columns})


def _segment_events(opt: Any, t0: float, t1: float, window_s: float,
                    first: bool) -> tuple[float, ...]:
    """Known event times of a segment: all of its time span for the first segment (an event
    inside its start window is then refused by name), after the start window of a restart."""
    lo = t0 if first else t0 + window_s
    return tuple(x for x in opt.event_times_s if lo <= x <= t1)


def _check_event_times(opt: Any, t: np.ndarray, t_start: float) -> None:
    """Refuse known event times outside the log or inside its start window (user errors,
    named here rather than turned into a failed segment)."""
    window = opt.config.start_window_s
    for x in opt.event_times_s:
        if not (np.isfinite(x) and t[0] <= x <= t[-1]):
            raise ValueError(f"--event-time {x} s is outside the log ({t[0]:.1f}–{t[-1]:.1f} s)")
        if x <= t_start + window:
            raise ValueError(f"--event-time {x} s falls inside the start window (the first "
                             f"{window:g} s of estimation, until {t_start + window:.1f} s); "
                             "events there are not supported")


def estimate_robust(
    record: FlightRecord | pd.DataFrame,
    options: Any = None,
    *,
    clean: CleanConfig | None = None,
    health: HealthConfig | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> PipelineResult:
    """Clean the input, estimate causally with restarts and health checks.

    Parameters
    ----------
    record : FlightRecord or DataFrame
        A canonical table, possibly with faults.
    options : EstimateOptions, optional
        What to run (:class:`~magheading.estimation.api.EstimateOptions`); the filter tuning is
        adapted at restarts.
    clean : CleanConfig, optional
    health : HealthConfig, optional
    progress : callable, optional
        ``progress(rows_done, rows_total)`` after each segment (the filter between two
        restarts) of the cleaned log.

    Returns
    -------
    PipelineResult
    """
    from .estimation.api import EstimateOptions, EstimateOutput, estimate
    from .estimation.engine import Engine
    from .estimation.inputs import prepare_inputs, slice_inputs
    from .estimation.output import estimate_frame

    opt = options or EstimateOptions()
    hcfg = health or HealthConfig()
    cleaned, rep = clean_record(record, clean)
    data = cleaned.data
    t = data["time_s"].to_numpy(float)
    n = len(data)
    good = np.all(np.isfinite(data[_MAG].to_numpy(float)), axis=1)
    if not good.any():
        raise RecordError(f"{cleaned.meta.get('source')}: {rep.unusable_summary()}")
    med = float(np.median(np.diff(t))) if n > 1 else 1.0
    min_rows = max(2, int(round(hcfg.min_segment_s / med)))
    # segment starts: first usable row, then the boundaries (moved to the next usable row)
    starts: list[tuple[int, DataFault | None]] = [(int(np.argmax(good)), None)]
    for b, kind in rep.boundaries:
        nxt = b + int(np.argmax(good[b:])) if good[b:].any() else n
        if nxt < n - min_rows and nxt - starts[-1][0] >= min_rows:
            starts.append((nxt, kind))
    filtered = opt.kind.runs_engine
    plain = filtered and not (opt.kind.follows_changes or opt.event_times_s)
    _check_event_times(opt, t, float(t[starts[0][0]]))
    pieces: list[tuple[int, pd.DataFrame]] = []
    seg_id = np.full(n, -1)
    restart_rows: list[int] = []
    restarts: list[Restart] = []
    events: list[Any] = []
    notes: list[str] = []
    queue = list(starts)
    k = 0
    n_div = 0
    base_cfg = opt.config
    t_in = (record.data if isinstance(record, FlightRecord) else record)["time_s"].to_numpy(float)
    last_state: Any = None  # engine state after the previous, uncut segment
    full_inputs: Any = None
    engine = Engine(replace(base_cfg, kind=opt.kind.filter_kind)) if plain else None
    healthy_end: int | None = None  # first failing row of the segment cut by a divergence
    field_model = opt.field_model
    delay_info: tuple[Any, Any] | None = None
    rate_info: tuple[float, int] | None = None  # update-rate limit applied (Hz, rows per block)
    evidence_info: dict[str, Any] | None = None  # eddy_evidence of the first segment
    while k < len(queue):
        s, why = queue[k]
        e = queue[k + 1][0] if k + 1 < len(queue) else n
        cfg = base_cfg
        cut_here = False
        if why is not None and pieces:
            prev = pieces[-1][1]
            ok_rows = prev[np.isfinite(prev["heading_mag_deg"])]
            if why is DataFault.DIVERGENCE and healthy_end is not None:
                # the last healthy estimate is the row before the failing windows
                ok_rows = ok_rows[ok_rows.index < healthy_end]
            if len(ok_rows):
                last_row = ok_rows.iloc[-1]
                cfg = _restart_config(base_cfg, last_row, hcfg,
                                      full_inflate=why is DataFault.DIVERGENCE)
                if why is DataFault.DIVERGENCE:
                    healthy = pieces[-1][0] + int(ok_rows.index[-1])
                    p_new = _hard_iron_at(data, healthy, s, last_row)
                    if p_new is not None:
                        cfg = replace(cfg, permanent_prior_nT=p_new,
                                      induced_sigma0=max(hcfg.induced_sigma_floor,
                                                         0.1 * base_cfg.induced_sigma0))
                        again = k > 0 and queue[k - 1][1] is DataFault.DIVERGENCE
                        if hcfg.restart_heading_propagated and not again:
                            cfg = replace(cfg, heading_sigma0_deg=_propagated_heading_sigma_deg(
                                data, healthy, s, last_row, base_cfg, cfg.heading_sigma0_deg))
            restart_rows.append(s)
            restarts.append(Restart(int(rep.kept_rows[s]), float(t[s]), why,
                                    float(cfg.heading_sigma0_deg)))
        warm = (why is not None and why is not DataFault.DIVERGENCE and last_state is not None
                and hcfg.continue_across_interruptions and engine is not None)
        if warm:
            warm, _ = covariance_healthy(last_state.P)
            warm = warm and not last_state.in_start_window
        out: EstimateOutput | None
        state_after: Any = None
        nis_seg: np.ndarray | None
        usable_seg: np.ndarray | None
        try:
            if warm:
                assert engine is not None
                if full_inputs is None:
                    full_inputs = prepare_inputs(cleaned, site=opt.site,
                                                 field_model=opt.field_model,
                                                 anomaly=opt.anomaly, axis_map=opt.axis_map)
                seg_in = slice_inputs(full_inputs, slice(s, e))
                reset = why is not DataFault.MISSING_MAG
                state_after, run = _continue(engine, last_state, seg_in,
                                             hcfg.restart_heading_sigma_deg, reset)
                frame = estimate_frame(seg_in, engine.layout, run.x, run.sigma, run.nis,
                                       run.gated, np.zeros(e - s, bool))
                out = EstimateOutput(frame, {}, seg_in)
                nis_seg, usable_seg = run.nis, np.ones(e - s, bool)
                sig0 = hcfg.restart_heading_sigma_deg if reset else float(
                    np.degrees(np.sqrt(last_state.P[0, 0])))
                restarts[-1] = replace(restarts[-1], continued=True, heading_sigma0_deg=sig0)
            else:
                sub = FlightRecord(data.iloc[s:e].reset_index(drop=True), dict(cleaned.meta))
                sw = cfg.start_window_s if filtered else 0.0
                seg_opt = replace(opt, config=cfg, event_times_s=_segment_events(
                    opt, float(t[s]), float(t[e - 1]), sw, first=not pieces))
                dropped = set(opt.event_times_s) - set(seg_opt.event_times_s)
                in_seg = [x for x in dropped if t[s] <= x <= t[e - 1]]
                if in_seg:
                    notes.append(f"event time(s) {in_seg} s fall inside a start window: ignored")
                out = estimate(sub, seg_opt)
                frame = out.frame
                field_model = out.summary.get("field_model", field_model)
                if delay_info is None and "delay_s" in out.summary:
                    delay_info = (out.summary["delay_s"], out.summary.get("delay_source"))
                if evidence_info is None and "eddy_evidence" in out.summary:
                    evidence_info = out.summary["eddy_evidence"]  # the first segment's window
                if rate_info is None and "update_rate_hz" in out.summary:
                    rate_info = (out.summary["update_rate_hz"],
                                 out.summary["update_block_samples"])
                events.extend(out.events)
                if out.result is not None:
                    state_after = out.result.final_state
                nis_seg = frame["nis"].to_numpy(float) if "nis" in frame else None
                usable_seg = ~frame["warmup"].to_numpy(bool) if "warmup" in frame else None
        except (ValueError, np.linalg.LinAlgError) as exc:
            rep.health.append(f"segment rows {s}-{e - 1} failed: {exc}")
            rep.events.append(FaultEvent(DataFault.SEGMENT_FAILED, int(rep.kept_rows[s]),
                                         int(rep.kept_rows[e - 1]), e - s, float(t[s]),
                                         "outputs NaN"))
            frame = _nan_frame(list(pieces[0][1].columns) if pieces else ["heading_mag_deg"],
                               e - s)
            out = None
            nis_seg = usable_seg = None
        if out is not None and state_after is not None:
            fine, why_p = covariance_healthy(state_after.P)
            x_ok = bool(np.all(np.isfinite(frame["heading_mag_deg"].to_numpy(float))))
            if not (fine and x_ok):
                msg = why_p if not fine else "non-finite estimate or sigma"
                rep.health.append(f"segment rows {s}-{e - 1}: {msg}")
                rep.events.append(FaultEvent(DataFault.UNHEALTHY_COVARIANCE,
                                             int(rep.kept_rows[s]), int(rep.kept_rows[e - 1]),
                                             e - s, float(t[s]), "reported"))
        if filtered and out is not None and nis_seg is not None and usable_seg is not None:
            div = nis_run_test(nis_seg, t[s:e], usable_seg, cfg.gate, hcfg,
                               gated=frame["gated"].to_numpy(bool))
            if div is not None:
                cut = s + div.declared_row + 1  # first row of the restarted filter
                if n_div < hcfg.max_restarts and e - cut >= min_rows and div.first_row >= 1:
                    n_div += 1
                    rep.events.append(FaultEvent(
                        DataFault.DIVERGENCE, int(rep.kept_rows[cut]), int(rep.kept_rows[cut]),
                        1, float(t[cut]), f"NIS run test failed from row "
                        f"{int(rep.kept_rows[s + div.first_row])}: restarted at the declaration "
                        "from the last healthy estimate with inflated covariance"))
                    frame = frame.iloc[:cut - s].reset_index(drop=True)
                    healthy_end = div.first_row
                    events = [ev for ev in events if ev.time_s <= t[cut - 1]]
                    queue.insert(k + 1, (cut, DataFault.DIVERGENCE))
                    e = cut
                    cut_here = True
                else:
                    rep.health.append(
                        f"NIS run test failed at row {int(rep.kept_rows[s + div.first_row])} "
                        "but no restart was possible (limit or end of log)")
        if filtered and out is not None:
            g = frame["gated"].to_numpy(bool) & good[s:e]
            add_rows = rep.kept_rows[s:e][g]
            for a, b in true_runs(np.isin(np.arange(rep.n_input), add_rows)):
                rep.events.append(FaultEvent(DataFault.GATED, a, b, b - a + 1,
                                             float(t_in[a]), "innovation gated"))
        last_state = state_after if not cut_here else None
        if not filtered and out is not None:
            frame = _dead_reckon_gaps(frame, data.iloc[s:e].reset_index(drop=True),
                                      base_cfg.heading_rw_deg_rts)
        pieces.append((s, frame))
        seg_id[s:e] = len(pieces) - 1
        k += 1
        if progress is not None:
            progress(e, n)
    rep.restarts.extend(restarts)
    out_frame = _assemble(pieces, n, t, t_in, rep, seg_id, restart_rows, good,
                          base_cfg.gate if filtered else None, cleaned.mag_nT)
    summary = _summary(opt, out_frame, rep, notes, events, cleaned, field_model)
    if delay_info is not None:
        summary["delay_s"], summary["delay_source"] = delay_info
    if rate_info is not None:
        summary["update_rate_hz"], summary["update_block_samples"] = rate_info
    if evidence_info is not None:
        summary["eddy_evidence"] = evidence_info
    return PipelineResult(out_frame, summary, rep, events)


def _sigma_columns(frame: pd.DataFrame) -> list[str]:
    # the declination's σ comes from the field model or the map, not from the innovations;
    # the true heading's σ is recomposed from the magnetic one (see _true_heading_sigma)
    return [c for c in frame.columns if (c.endswith("_sigma") or c.endswith("_sigma_deg")
            or c.endswith("_sigma_nT")) and c not in ("declination_sigma_deg",
                                                      "heading_sigma_deg")]


def _true_heading_sigma(full: pd.DataFrame) -> None:
    """``heading_sigma_deg`` = √(σ_ψm² + σ_D²) from the final magnetic σ (after inflation and
    dead reckoning) and the declination's σ."""
    if "declination_sigma_deg" in full and "heading_sigma_deg" in full:
        full["heading_sigma_deg"] = np.hypot(full["heading_mag_sigma_deg"].to_numpy(float),
                                             full["declination_sigma_deg"].to_numpy(float))


def _add_health(full: pd.DataFrame, gate: float | None,
                mag_nT: np.ndarray | None = None) -> None:
    """``health`` and ``sigma_inflation`` columns on the cleaned rows (in time order, causal
    trailing window; :func:`~magheading.analysis.health.row_health`), σ columns inflated; with
    the cleaned magnetometer ``mag_nT`` (rows, 3), ``local_field_sigma_deg``
    (:func:`~magheading.analysis.health.local_field_sigma_deg`) combined into the heading σ."""
    cfg = RowHealthConfig()
    h = full["heading_mag_deg"].to_numpy(float)
    if gate is None or "nis" not in full:  # fixed-coefficient baselines: no innovations
        full["health"] = np.where(np.isfinite(h), Health.OK.value, Health.LOST.value)
        full["sigma_inflation"] = 1.0
        _true_heading_sigma(full)
        return
    rh = row_health(full["time_s"].to_numpy(float), full["nis"].to_numpy(float),
                    full["gated"].to_numpy(bool), full["warmup"].to_numpy(bool), gate, cfg)
    health = rh.health.copy()
    health[~np.isfinite(h)] = Health.LOST.value
    full["health"] = health
    full["sigma_inflation"] = rh.sigma_inflation
    for c in _sigma_columns(full):
        full[c] = full[c].to_numpy(float) * rh.sigma_inflation
    if cfg.local_field and mag_nT is not None:
        loc = local_field_sigma_deg(full, mag_nT, cfg)
        full["local_field_sigma_deg"] = loc
        full["heading_mag_sigma_deg"] = np.hypot(full["heading_mag_sigma_deg"].to_numpy(float),
                                                 loc)
    _true_heading_sigma(full)


def _assemble(pieces: list[tuple[int, pd.DataFrame]], n: int, t: np.ndarray, t_in: np.ndarray,
              rep: FaultReport, seg_id: np.ndarray, restart_rows: list[int],
              good: np.ndarray, gate: float | None,
              mag_nT: np.ndarray | None = None) -> pd.DataFrame:
    """One output row per input row, in input order, with the bookkeeping columns."""
    parts = [fr.set_axis(np.arange(s, s + len(fr))) for s, fr in pieces]
    full = pd.concat(parts).reindex(np.arange(n))
    full["time_s"] = t
    for c in ("gated", "warmup", "disturbed"):
        if c in full:
            full[c] = full[c].astype("boolean").fillna(False).astype(bool)
    _add_health(full, gate, mag_nT)
    rmap = rep.row_map
    valid = rmap >= 0
    out_frame = full.iloc[np.where(valid, rmap, 0)].reset_index(drop=True)
    if (~valid).any():
        for c in out_frame.columns:
            if c == "health":
                out_frame.loc[~valid, c] = Health.LOST.value
            elif out_frame[c].dtype == bool:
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
    return out_frame


def _finite_or_none(v: Any) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if np.isfinite(f) else None


def _summary(opt: Any, frame: pd.DataFrame, rep: FaultReport, notes: list[str],
             events: list[Any], cleaned: FlightRecord, field_model: str) -> dict[str, Any]:
    """JSON-ready summary (no NaN: missing values are ``None``)."""
    ok = np.isfinite(frame["heading_mag_deg"].to_numpy(float))
    last = frame[ok].iloc[-1] if ok.any() else None
    t = frame["input_time_s"].to_numpy(float)
    tf = t[np.isfinite(t)]
    nis = frame["nis"].to_numpy(float) if "nis" in frame else np.full(len(frame), np.nan)
    gated = frame["gated"].to_numpy(bool) if "gated" in frame else np.zeros(len(frame), bool)
    used = frame["used"].to_numpy(bool)
    taken = np.isfinite(nis) & ~gated
    summary: dict[str, Any] = {
        "estimator": opt.kind.value,
        "samples": int(len(frame)),
        "duration_s": float(tf[-1] - tf[0]) if tf.size > 1 else 0.0,
        "rows_with_estimate": int(ok.sum()),
        "gated": int((gated & used).sum()),
        "gated_share": float((gated & used).sum() / max(int(used.sum()), 1)),
        "field_model": field_model,
        "final_heading_mag_deg": None if last is None else _finite_or_none(
            last["heading_mag_deg"]),
        "final_heading_mag_sigma_deg": None if last is None else _finite_or_none(
            last["heading_mag_sigma_deg"]),
        "final_heading_deg": None if last is None else _finite_or_none(last.get("heading_deg")),
        "final_inclination_deg": None if last is None else _finite_or_none(
            last.get("inclination_deg")),
        "final_field_nT": None if last is None else _finite_or_none(last.get("field_nT")),
        "mean_nis": _finite_or_none(np.mean(nis[taken])) if taken.any() else None,
        "faults": dict(rep.counts),
        "restarts": [{"row": r.row, "time_s": r.time_s, "reason": r.reason.value,
                      "continued": r.continued} for r in rep.restarts],
        "notes": list(cleaned.meta.get("notes", [])) + notes + list(rep.health),
    }
    health = frame["health"].to_numpy(object)
    counts = {h.value: int(np.sum(health == h.value)) for h in Health}
    summary["health"] = counts
    summary["health_verdict"] = health_verdict(frame)
    if opt.kind.follows_changes or opt.event_times_s:
        summary.update(events_summary(events))
    return summary


def health_verdict(frame: pd.DataFrame) -> str:
    """One word for a whole estimate: ``lost`` when more than 20 % of the rows after the first
    start window are lost, ``degraded`` when more than 20 % of them are not ok, else ``ok``.
    A log that ends inside its start window is ``degraded`` at best (plain-EKF outputs)."""
    health = frame["health"].to_numpy(object)
    warm = frame["warmup"].to_numpy(bool) if "warmup" in frame else np.zeros(len(frame), bool)
    # rows before the first start window (no estimate yet, e.g. leading rows without attitude)
    # do not count: the verdict starts at the end of the first window
    first_warm = np.flatnonzero(warm)
    start = int(first_warm[0]) if first_warm.size else 0
    settled = start + np.flatnonzero(~warm[start:])
    rows = health[settled[0]:] if settled.size else health[start:]
    if rows.size == 0:
        return Health.LOST.value
    if np.mean(rows == Health.LOST.value) > 0.2:
        return Health.LOST.value
    if np.mean(rows != Health.OK.value) > 0.2:
        return Health.DEGRADED.value
    return Health.OK.value
