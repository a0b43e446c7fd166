"""Robust estimation: input cleaning, fault reports and filter health around the estimator.

Pipeline of :func:`estimate_robust`::

    raw table ──clean_record──▶ cleaned record + FaultReport ──segments──▶ api.estimate per
    segment (restarted from the last healthy estimate) ──health checks──▶ one row per INPUT row

Decisions (documented once here)
--------------------------------
* **Non-finite timestamps** and **duplicated timestamps** (same time as the previous kept row):
  the row is dropped; its output row repeats the estimate of the kept row at that time.
* **Time going backwards**: if the time stays below the last kept time for at least
  ``reset_min_samples`` rows, it is a *clock reset*: the rest of the log is re-based so that the
  reset step equals the median step, and the estimator is restarted there.  A shorter excursion
  is a burst of *out-of-order* rows: they are dropped (output = estimate of the previous row).
* **Gaps** (a step above ``gap_factor`` × median step and ``min_gap_s``): kept as real time (a
  dropout), and the estimator is restarted after it (a forward time jump cannot be told from a
  dropout, and either leaves the heading propagation unverified).
* **Irregular steps** (outside 0.5–1.5 × median): counted only.
* **Missing magnetometer samples** (NaN/inf), **saturation** (an axis at or beyond
  ``saturation_limit_nT``, or holding, for ``rail_min_samples``, one value within 10 % of its
  largest magnitude that the neighbouring samples never exceed),
  **a stuck axis** (one axis exactly constant for ``stuck_min_s`` while the others move) and
  **frozen attitude** (pitch and roll exactly constant for ``frozen_min_s``): the magnetometer
  sample becomes NaN, which the filter treats as prediction only.  The heading rate of a frozen
  INS is not trusted either: the estimator restarts after a freeze and after a measurement outage
  longer than ``outage_restart_s``.
* **Spikes** (an axis more than ``spike_threshold_nT`` from its 5-sample running median): counted
  and left to the filter's innovation gate (its gated count is reported beside).
* Structural problems (missing columns, text in numeric columns, units) are not repairable: they
  raise :class:`~magheading.record.RecordError` naming the problem.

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

import enum
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import pandas as pd
from scipy.stats import chi2

from .record import FlightRecord, RecordError, validate_frame

__all__ = [
    "DataFault",
    "CleanConfig",
    "HealthConfig",
    "FaultEvent",
    "Restart",
    "FaultReport",
    "clean_record",
    "nis_run_test",
    "covariance_healthy",
    "estimate_robust",
]

_MAG = ["mag_x_nT", "mag_y_nT", "mag_z_nT"]


class DataFault(enum.StrEnum):
    """Kinds of handled input problems and filter events."""

    NAN_TIME = "nan_time"
    DUPLICATE_TIME = "duplicate_time"
    OUT_OF_ORDER = "out_of_order"
    TIME_RESET = "time_reset"
    GAP = "gap"
    IRREGULAR_RATE = "irregular_rate"
    MISSING_MAG = "missing_mag"
    MISSING_ATTITUDE = "missing_attitude"
    MISSING_RATE = "missing_rate"
    SATURATION = "saturation"
    STUCK_AXIS = "stuck_axis"
    FROZEN_ATTITUDE = "frozen_attitude"
    SPIKE = "spike"
    GATED = "gated"
    DIVERGENCE = "divergence"
    UNHEALTHY_COVARIANCE = "unhealthy_covariance"
    SEGMENT_FAILED = "segment_failed"


@dataclass(frozen=True)
class CleanConfig:
    """Thresholds of :func:`clean_record` (see the module notes for what each one does)."""

    gap_factor: float = 3.0
    min_gap_s: float = 0.5
    reset_min_samples: int = 5
    saturation_limit_nT: float | None = None
    rail_min_samples: int = 3
    stuck_min_s: float = 3.0
    frozen_min_s: float = 2.0
    spike_threshold_nT: float = 3000.0
    outage_restart_s: float = 5.0

    def __post_init__(self) -> None:
        if not self.gap_factor > 1:
            raise ValueError("CleanConfig.gap_factor must be > 1")
        if self.reset_min_samples < 1 or self.rail_min_samples < 2:
            raise ValueError("CleanConfig: reset_min_samples >= 1 and rail_min_samples >= 2")
        if self.saturation_limit_nT is not None and not self.saturation_limit_nT > 0:
            raise ValueError("CleanConfig.saturation_limit_nT must be > 0")
        for name in ("stuck_min_s", "frozen_min_s", "spike_threshold_nT", "outage_restart_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"CleanConfig.{name} must be > 0")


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
class FaultEvent:
    """One run of consecutive rows with the same problem.

    Attributes
    ----------
    kind : DataFault
    first_row, last_row : int
        Positions in the INPUT table (inclusive).
    count : int
        Rows concerned.
    time_s : float
        Input time of the first row, s.
    action : str
        What was done.
    """

    kind: DataFault
    first_row: int
    last_row: int
    count: int
    time_s: float
    action: str

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind.value, "first_row": self.first_row, "last_row": self.last_row,
                "count": self.count, "time_s": self.time_s, "action": self.action}


@dataclass(frozen=True)
class Restart:
    """A restart of the estimator at an input row, with the reason."""

    row: int
    time_s: float
    reason: DataFault
    heading_sigma0_deg: float
    continued: bool = False


@dataclass
class FaultReport:
    """Everything :func:`clean_record` and :func:`estimate_robust` handled.

    Attributes
    ----------
    n_input : int
        Rows of the input table.
    events : list of FaultEvent
    kept_rows : ndarray (M,)
        Input row of each cleaned-record row.
    row_map : ndarray (n_input,)
        Cleaned-record row whose estimate each input row receives (-1: none, e.g. rows before
        the first usable timestamp).
    boundaries : list of int
        Cleaned rows where the estimator must restart (gap, clock reset, freeze, outage).
    restarts : list of Restart
    health : list of str
        Health-check notes.
    """

    n_input: int
    events: list[FaultEvent] = field(default_factory=list)
    kept_rows: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    row_map: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    boundaries: list[tuple[int, DataFault]] = field(default_factory=list)
    restarts: list[Restart] = field(default_factory=list)
    health: list[str] = field(default_factory=list)

    @property
    def counts(self) -> dict[str, int]:
        """Rows per fault kind."""
        out: dict[str, int] = {}
        for e in self.events:
            out[e.kind.value] = out.get(e.kind.value, 0) + e.count
        return out

    def rows_of(self, kind: DataFault) -> np.ndarray:
        """Input rows flagged with ``kind``."""
        parts = [np.arange(e.first_row, e.last_row + 1) for e in self.events if e.kind is kind]
        return np.unique(np.concatenate(parts)) if parts else np.zeros(0, int)

    def lines(self) -> list[str]:
        """Human-readable summary, one line per event kind, restart and health note."""
        out = [f"input rows: {self.n_input}, used rows: {self.kept_rows.size}"]
        for kind, n in sorted(self.counts.items()):
            ev = [e for e in self.events if e.kind.value == kind]
            where = ", ".join(f"{e.first_row}" + (f"-{e.last_row}" if e.last_row > e.first_row
                                                   else "") for e in ev[:4])
            more = ", …" if len(ev) > 4 else ""
            out.append(f"{kind}: {n} rows in {len(ev)} run(s) at rows {where}{more}: "
                       f"{ev[0].action}")
        for r in self.restarts:
            how = ("new start" if not r.continued else "state carried over" +
                   ("" if r.reason is DataFault.MISSING_MAG else ", heading re-derived"))
            out.append(f"restart at row {r.row} (t={r.time_s:.1f} s): {r.reason.value}, "
                       f"{how}, heading σ0 {r.heading_sigma0_deg:.2g}°")
        out += [f"health: {h}" for h in self.health]
        return out

    def to_dict(self) -> dict[str, Any]:
        return {"n_input": self.n_input, "n_used": int(self.kept_rows.size),
                "counts": self.counts, "events": [e.to_dict() for e in self.events],
                "restarts": [{"row": r.row, "time_s": r.time_s, "reason": r.reason.value,
                              "heading_sigma0_deg": r.heading_sigma0_deg,
                              "continued": r.continued}
                             for r in self.restarts],
                "health": list(self.health)}


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Inclusive ``(first, last)`` index runs where ``mask`` is True."""
    m = np.asarray(mask, bool)
    if not m.any():
        return []
    d = np.diff(np.r_[0, m.astype(np.int8), 0])
    starts = np.flatnonzero(d == 1)
    ends = np.flatnonzero(d == -1) - 1
    return list(zip(starts.tolist(), ends.tolist(), strict=True))


def _constant_runs(v: np.ndarray, min_len: int) -> np.ndarray:
    """Mask of samples inside runs of exactly repeated values at least ``min_len`` long
    (the first sample of a run is the last good one and is not flagged)."""
    same = np.r_[False, np.diff(v) == 0.0]
    out = np.zeros(v.size, bool)
    for a, b in _runs(same):
        if b - a + 2 >= min_len:
            out[a: b + 1] = True
    return out


def _bridge_breaks(mask: np.ndarray, v: np.ndarray, max_break: int = 3) -> np.ndarray:
    """Join runs of ``mask`` separated by at most ``max_break`` samples when the value on both
    sides is the same (a spike or a glitch on a stuck axis does not end the fault)."""
    out = mask.copy()
    runs = _runs(mask)
    for (_, b0), (a1, _) in zip(runs[:-1], runs[1:], strict=True):
        if 0 < a1 - b0 - 1 <= max_break and v[b0] == v[a1]:
            out[b0 + 1: a1] = True
    return out


def _structural_check(df: pd.DataFrame, source: str) -> None:
    rep = validate_frame(df, source)
    fatal = [e for e in rep.errors if "time_s" not in e]
    if fatal:
        raise RecordError("; ".join(fatal))


def clean_record(
    record: FlightRecord | pd.DataFrame, config: CleanConfig | None = None,
    source: str | None = None,
) -> tuple[FlightRecord, FaultReport]:
    """Detect and handle bad samples (see the module notes for every decision).

    Parameters
    ----------
    record : FlightRecord or DataFrame
        The input; a table may break the record contract in ways this function repairs (time
        order, duplicates).
    config : CleanConfig, optional
    source : str, optional
        Name used in messages (defaults to the record's ``source`` metadata).

    Returns
    -------
    cleaned : FlightRecord
        Valid canonical record (strictly increasing time; unusable magnetometer samples NaN).
    report : FaultReport
        Events with input-row positions, the input→cleaned row map and the restart boundaries.

    Raises
    ------
    RecordError
        Problems no cleaning can repair (missing columns, non-numeric data, unit errors, fewer
        than two usable timestamps).
    """
    cfg = config or CleanConfig()
    if isinstance(record, FlightRecord):
        df0, meta = record.data, dict(record.meta)
    else:
        df0, meta = record, {}
    src = source or str(meta.get("source", "record"))
    df0 = df0.drop(columns=[c for c in df0.columns if str(c).startswith("_")])
    df0 = df0.reset_index(drop=True)
    _structural_check(df0, src)
    n_in = len(df0)
    rep = FaultReport(n_input=n_in)
    t_in = df0["time_s"].to_numpy(float)

    def add(kind: DataFault, rows: np.ndarray, action: str) -> None:
        for a, b in _runs(np.isin(np.arange(n_in), rows)):
            rep.events.append(FaultEvent(kind, a, b, b - a + 1, float(t_in[a]), action))

    # --- timestamps ---------------------------------------------------------------------------
    finite_t = np.isfinite(t_in)
    add(DataFault.NAN_TIME, np.flatnonzero(~finite_t), "row dropped")
    pos_dt = np.diff(t_in[finite_t])
    pos_dt = pos_dt[pos_dt > 0]
    if pos_dt.size == 0:
        raise RecordError(f"{src}: fewer than two distinct finite timestamps")
    med = float(np.median(pos_dt))
    t = t_in.copy()
    keep = np.zeros(n_in, bool)
    dup, ooo, resets = [], [], []
    last = -np.inf
    offset = 0.0
    cand = np.flatnonzero(finite_t)
    for j, i in enumerate(cand):
        ti = t_in[i] + offset
        if ti > last:
            keep[i], t[i], last = True, ti, ti
            continue
        if ti == last:
            dup.append(i)
            continue
        ahead = cand[j + 1: j + 1 + cfg.reset_min_samples]
        if ahead.size >= cfg.reset_min_samples and np.all(t_in[ahead] + offset < last):
            offset += last + med - ti
            ti = t_in[i] + offset
            keep[i], t[i], last = True, ti, ti
            resets.append(i)
        else:
            ooo.append(i)
    add(DataFault.DUPLICATE_TIME, np.array(dup, int), "row dropped (same time as previous)")
    add(DataFault.OUT_OF_ORDER, np.array(ooo, int), "row dropped (time went backwards)")
    add(DataFault.TIME_RESET, np.array(resets, int),
        "clock reset: later time re-based, estimator restarted")
    kept = np.flatnonzero(keep)
    if kept.size < 2:
        raise RecordError(f"{src}: fewer than two usable timestamps")
    row_map = np.full(n_in, -1, int)
    row_map[kept] = np.arange(kept.size)
    # dropped rows take the estimate of the last kept row before them
    filled = np.maximum.accumulate(np.where(row_map >= 0, row_map, -1))
    row_map = filled
    df = df0.iloc[kept].reset_index(drop=True).copy()
    df["time_s"] = t[kept]
    tc = t[kept]
    dt = np.diff(tc)
    gap = np.r_[False, dt > max(cfg.gap_factor * med, cfg.min_gap_s)]
    add(DataFault.GAP, kept[gap], "gap kept as time; estimator restarted after it")
    irregular = np.r_[False, ((dt < 0.5 * med) | (dt > 1.5 * med))] & ~gap
    add(DataFault.IRREGULAR_RATE, kept[irregular], "counted (filter uses the actual step)")
    boundaries: list[tuple[int, DataFault]] = [(int(i), DataFault.GAP)
                                               for i in np.flatnonzero(gap)]
    boundaries += [(int(row_map[i]), DataFault.TIME_RESET) for i in resets]

    # --- magnetometer and attitude ---------------------------------------------------------------
    mag = df[_MAG].to_numpy(float).copy()
    unusable = np.zeros(len(df), bool)
    miss = ~np.all(np.isfinite(mag), axis=1)
    add(DataFault.MISSING_MAG, kept[miss], "prediction only")
    unusable |= miss
    pr = df[["pitch_deg", "roll_deg"]].to_numpy(float)
    miss_att = ~np.all(np.isfinite(pr), axis=1) & ~miss
    add(DataFault.MISSING_ATTITUDE, kept[miss_att], "prediction only")
    unusable |= miss_att
    if "yaw_rate_dps" in df:
        mr = ~np.isfinite(df["yaw_rate_dps"].to_numpy(float))
        mr[0] = False
        add(DataFault.MISSING_RATE, kept[mr], "heading rate held at 0")
    sat = np.zeros(len(df), bool)
    for j in range(3):
        v = mag[:, j]
        with np.errstate(invalid="ignore"):
            if cfg.saturation_limit_nT is not None:
                sat |= np.abs(v) >= cfg.saturation_limit_nT
            if not np.isfinite(v).any():
                continue
            top = float(np.nanmax(np.abs(v)))
            const = _constant_runs(v, cfg.rail_min_samples)
            for a, b in _runs(const):
                # a rail: one value near the axis's extreme that its neighbours never exceed
                lo, hi = max(a - 1 - (b - a + 1), 0), min(b + 1 + (b - a + 1), v.size)
                around = np.abs(np.r_[v[lo: max(a - 1, 0)], v[b + 1: hi]])
                around = around[np.isfinite(around)]
                if abs(v[b]) >= 0.9 * top and (around.size == 0 or around.max() <= abs(v[b])):
                    sat[max(a - 1, 0): b + 1] = True
    sat &= ~miss
    add(DataFault.SATURATION, kept[sat], "sample at the rail: prediction only")
    unusable |= sat
    m_stuck = max(2, int(round(cfg.stuck_min_s / med)) + 1)
    stuck = np.zeros(len(df), bool)
    const_axes = np.column_stack([_bridge_breaks(_constant_runs(mag[:, j], m_stuck), mag[:, j])
                                  for j in range(3)])
    moving = ~np.all(np.r_[[[False] * 3], np.diff(mag, axis=0) == 0.0], axis=1)
    for j in range(3):
        stuck |= const_axes[:, j] & ~sat & ~miss
    stuck &= moving | np.all(const_axes, axis=1)
    add(DataFault.STUCK_AXIS, kept[stuck], "axis constant: prediction only")
    unusable |= stuck
    m_frozen = max(2, int(round(cfg.frozen_min_s / med)) + 1)
    frozen = _constant_runs(pr[:, 0], m_frozen) & _constant_runs(pr[:, 1], m_frozen)
    add(DataFault.FROZEN_ATTITUDE, kept[frozen],
        "attitude frozen: prediction only, estimator restarted after it")
    unusable |= frozen
    for _, b in _runs(frozen):
        if b + 1 < len(df):
            boundaries.append((b + 1, DataFault.FROZEN_ATTITUDE))
    mag[unusable] = np.nan
    m_out = max(2, int(round(cfg.outage_restart_s / med)))
    for a, b in _runs(unusable & ~frozen):
        if b - a + 1 >= m_out and b + 1 < len(df):
            boundaries.append((b + 1, DataFault.MISSING_MAG))
    # spikes: far from the running median (left to the filter's gate)
    med5 = pd.DataFrame(mag).rolling(5, center=True, min_periods=3).median().to_numpy()
    with np.errstate(invalid="ignore"):
        spike = np.any(np.abs(mag - med5) > cfg.spike_threshold_nT, axis=1)
    add(DataFault.SPIKE, kept[spike], "left to the innovation gate")
    df[_MAG] = mag
    rep.events.sort(key=lambda e: (e.first_row, e.kind.value))
    rep.kept_rows = kept
    rep.row_map = row_map
    rep.boundaries = sorted({b: k for b, k in sorted(boundaries, reverse=True)}.items())
    meta = {**meta, "source": src, "cleaned": True}
    try:
        cleaned = FlightRecord(df, meta)
    except RecordError as exc:
        raise RecordError(f"{src}: unusable after cleaning: {exc}") from exc
    return cleaned, rep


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
    for a, b in _runs(bad):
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
        raise RecordError(f"{cleaned.meta.get('source')}: no usable magnetometer sample")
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
                rep.restarts[-1] = replace(rep.restarts[-1], continued=True,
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
            for a, b in _runs(np.isin(np.arange(rep.n_input), add_rows)):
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
