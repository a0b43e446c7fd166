"""Input cleaning: turn a raw table into a valid canonical record plus a report of every fault.

:func:`clean_record` sits between the record contract (:mod:`magheading.record`) and the
estimators: it repairs what can be repaired (time order, duplicates, unusable samples), says
what it did in a :class:`FaultReport` (events with INPUT row positions, the input → cleaned
row map, the rows where an estimator must restart) and raises
:class:`~magheading.record.RecordError` for what cannot be repaired.
:func:`magheading.pipeline.estimate_robust` runs the filters on its output.

Causality
---------
Every decision about a row — dropped or kept, its time, flagged or not, its filled heading rate,
a restart there — uses that row and earlier rows only, as a live logger would have to: cleaning
a log cut after row ``n`` gives rows ``0 … n-1`` exactly what cleaning the whole log gives them.
So a fault is flagged from the row at which it can be recognised, not from where it began:
the earlier rows of a frozen, stuck or railed run were used as they came (the filter's
innovation gate sees them), and no row already produced is rewritten.  The time scale of a row
(*the step* below) is the median of the (up to 100) time steps before it.

Decisions (documented once here)
--------------------------------
* **Infinite values** in the sensor columns (magnetometer, attitude, heading rate, INS yaw) are
  read as missing (NaN) and handled below; an infinite pitch does not make the log "out of
  range".
* **Non-finite timestamps** and **duplicated timestamps** (same time as the previous kept row):
  the row is dropped; its output row repeats the estimate of the kept row before it.
* **Time going backwards** (below the last kept time): the row is dropped as *out of order*
  (output = estimate of the previous kept row) until ``reset_min_samples`` consecutive rows have
  stayed below the last kept time; at that row a *clock reset* is declared: it and the rest of
  the log are re-based so that the reset step equals the step, and the estimator restarts
  there.  The rows of the excursion before the declaration stay dropped (out of order).
* **Gaps** (a step above ``gap_factor`` × the step and ``min_gap_s``): kept as real time (a
  dropout), and the estimator is restarted after it (a forward time jump cannot be told from a
  dropout, and either leaves the heading propagation unverified).
* **Irregular steps** (outside 0.5–1.5 × the step): counted only.
* **Missing magnetometer samples** (NaN/inf) and **missing attitude** (pitch or roll NaN/inf,
  also at the start or the end of the log, and also on rows whose magnetometer sample is
  missing: both kinds are flagged): per row.
* **Saturation**: an axis at or beyond ``saturation_limit_nT`` (per row), or a *rail*: an axis
  holding exactly one value for ``rail_min_samples`` rows (and for ``rail_min_s``: a quantized
  sensor sampled fast repeats its peaks), flagged from the row where the value
  has been held that many rows to the end of the hold, when at that row the value is within
  10 % of the largest magnitude of the axis so far (rows up to it, spikes left out) and the
  ``rail_min_samples`` samples before the hold exist, are finite and do not exceed it (a hold
  that opens the log or follows a hole shows no extreme).  A dead axis held at 0 is no rail.
* **A stuck or dead axis** (one axis exactly constant while the others move, or all three
  constant): flagged from the row at which the value has been held for ``stuck_min_s`` to the
  end of the hold (also when the hold opens the log: its first rows are used).  A glitch of at most 3 samples does not end a recognised fault: when the
  axis comes back to exactly the held value, the flag resumes at once (the glitch rows
  themselves were used as they came; a large one is a spike).
* **Frozen attitude** (pitch and roll exactly constant): flagged from the row at which both have
  been held for ``frozen_min_s`` to the end of the freeze.  The estimator restarts at the row
  after a freeze (the heading rate of a frozen INS is not trusted either).
* Every flagged magnetometer sample becomes NaN, which the filter treats as prediction only, so
  an estimator starts at the first row where both the magnetometer and the attitude are usable
  (:attr:`FaultReport.first_usable`).  The estimator restarts at the row after a measurement
  outage (unusable rows other than a freeze) of at least ``outage_restart_s``.
* **Missing heading rate** (the rate source only: ``yaw_rate_dps`` when present, else
  ``ins_yaw_deg``): ``yaw_rate_dps`` is filled from the increment of ``ins_yaw_deg`` into the
  row where that row's and the previous INS yaw exist, else held at the last rate of an earlier
  row (rows ≥ 1), else (before any rate) set to 0.  A missing ``ins_yaw_deg`` after the first
  value holds the last value (rate 0 through the hole), and the first value after the hole
  carries the whole heading change across it (along the shortest turn); before the first value
  it holds that value (its only effect is an increment of 0 into every row up to the first
  value).  A NaN ``ins_yaw_deg`` beside a ``yaw_rate_dps`` column is left alone (the filters do
  not read it).
* **Spikes** (a usable sample with an axis more than ``spike_threshold_nT`` from the median of
  the sensor's last 5 samples of that axis, the row's own included, at least 3 of them
  finite): counted and left to the filter's innovation gate (its gated count is reported
  beside).  A one- or two-sample spike is caught and its neighbours are not; after a step of
  the field larger than the threshold the first two rows of the new level are counted too.
* Structural problems (missing columns, text in numeric columns, units) are not repairable: they
  raise :class:`~magheading.record.RecordError` naming the problem.  A log in which no row has
  both a usable magnetometer sample and attitude is cleaned and reported (all rows flagged);
  :meth:`FaultReport.unusable_summary` says why, for the error an estimator raises.
"""

from __future__ import annotations

import enum
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import pandas as pd

from .record import FlightRecord, RecordError, validate_frame

__all__ = [
    "DataFault",
    "CleanConfig",
    "FaultEvent",
    "FaultReport",
    "RestartInfo",
    "clean_record",
    "true_runs",
]

_MAG = ["mag_x_nT", "mag_y_nT", "mag_z_nT"]
_ATT = ["pitch_deg", "roll_deg"]
#: Sensor columns whose infinite values are read as missing.
_SENSOR_COLUMNS = (*_MAG, *_ATT, "yaw_rate_dps", "ins_yaw_deg")
#: Time steps behind the step of a row (their median).
_STEP_WINDOW = 100
#: Samples of a glitch after which a stuck axis that returns to its held value is still stuck.
_MAX_GLITCH = 3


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


#: Kinds that make a row's magnetometer sample unusable, with the words used in messages.
_UNUSABLE_WORDS: dict[DataFault, str] = {
    DataFault.MISSING_ATTITUDE: "attitude (pitch/roll) missing",
    DataFault.MISSING_MAG: "magnetometer sample missing",
    DataFault.SATURATION: "magnetometer saturated",
    DataFault.STUCK_AXIS: "magnetometer axis stuck or dead (constant)",
    DataFault.FROZEN_ATTITUDE: "attitude frozen (pitch and roll constant)",
}


@dataclass(frozen=True)
class CleanConfig:
    """Thresholds of :func:`clean_record` (see the module notes for what each one does)."""

    gap_factor: float = 3.0
    min_gap_s: float = 0.5
    reset_min_samples: int = 3
    saturation_limit_nT: float | None = None
    rail_min_samples: int = 3
    rail_min_s: float = 0.1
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


class RestartInfo(Protocol):
    """What a :class:`FaultReport` reads of an estimator restart
    (:class:`magheading.robust.Restart` is one)."""

    @property
    def row(self) -> int: ...
    @property
    def time_s(self) -> float: ...
    @property
    def reason(self) -> DataFault: ...
    @property
    def heading_sigma0_deg(self) -> float: ...
    @property
    def continued(self) -> bool: ...


@dataclass
class FaultReport:
    """Everything :func:`clean_record` and :func:`magheading.robust.estimate_robust` handled.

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
    boundaries : list of (int, DataFault)
        Cleaned rows where the estimator must restart (gap, clock reset, freeze, outage).
    restarts : list of RestartInfo
        Filled by the estimator.
    health : list of str
        Health-check notes.
    usable : ndarray (M,) bool
        Cleaned rows whose magnetometer sample reaches the filter (magnetometer and attitude
        both usable).
    empty_columns : tuple of str
        Magnetometer and attitude columns without a single finite value.
    constant_columns : tuple of str
        Magnetometer and attitude columns holding one value over the whole log (dead or frozen).
    """

    n_input: int
    events: list[FaultEvent] = field(default_factory=list)
    kept_rows: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    row_map: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    boundaries: list[tuple[int, DataFault]] = field(default_factory=list)
    restarts: list[RestartInfo] = field(default_factory=list)
    health: list[str] = field(default_factory=list)
    usable: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    empty_columns: tuple[str, ...] = ()
    constant_columns: tuple[str, ...] = ()

    @property
    def counts(self) -> dict[str, int]:
        """Rows per fault kind."""
        out: dict[str, int] = {}
        for e in self.events:
            out[e.kind.value] = out.get(e.kind.value, 0) + e.count
        return out

    @property
    def first_usable(self) -> int | None:
        """First cleaned row with a usable magnetometer sample and attitude (``None``: none)."""
        idx = np.flatnonzero(self.usable)
        return int(idx[0]) if idx.size else None

    def rows_of(self, kind: DataFault) -> np.ndarray:
        """Input rows flagged with ``kind``."""
        parts = [np.arange(e.first_row, e.last_row + 1) for e in self.events if e.kind is kind]
        return np.unique(np.concatenate(parts)) if parts else np.zeros(0, int)

    def unusable_summary(self) -> str:
        """Why rows lack a usable measurement, most frequent reason first (the message of the
        error raised when no row is usable)."""
        n = int(self.kept_rows.size)
        counts = self.counts
        parts = []
        if self.empty_columns:
            parts.append(f"no finite value in {', '.join(self.empty_columns)}")
        if self.constant_columns:
            parts.append(f"one value in every row of {', '.join(self.constant_columns)}")
        found = sorted(((counts.get(k.value, 0), words) for k, words in _UNUSABLE_WORDS.items()),
                       key=lambda cw: -cw[0])
        parts += [f"{words} in {c} of {n} rows" for c, words in found if c > 0]
        bad = n - int(np.count_nonzero(self.usable))
        head = ("no row has both a usable magnetometer sample and attitude" if bad == n else
                f"{bad} of {n} rows lack a usable magnetometer sample with attitude")
        return head + (": " + "; ".join(parts) if parts else "")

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


def true_runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Inclusive ``(first, last)`` index runs where ``mask`` is True."""
    m = np.asarray(mask, bool)
    if not m.any():
        return []
    d = np.diff(np.r_[0, m.astype(np.int8), 0])
    starts = np.flatnonzero(d == 1)
    ends = np.flatnonzero(d == -1) - 1
    return list(zip(starts.tolist(), ends.tolist(), strict=True))


def _trailing_step(t: np.ndarray) -> np.ndarray:
    """The step of each row: median of the (up to ``_STEP_WINDOW``) steps before it; rows 0
    and 1 take the first step (``t`` has at least two rows)."""
    dt = np.diff(t)
    med = pd.Series(dt).rolling(_STEP_WINDOW, min_periods=1).median().to_numpy()
    return np.r_[dt[0], dt[0], med[:-1]]


def _rows_for(duration_s: float, step: np.ndarray, extra: int = 1) -> np.ndarray:
    """Rows spanning ``duration_s`` at each row's step (at least 2)."""
    return np.maximum(2, np.rint(duration_s / step).astype(int) + extra)


def _held(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each row, how many consecutive rows up to it hold exactly its value (0 where not
    finite) and the first row of that hold."""
    idx = np.arange(v.size)
    with np.errstate(invalid="ignore"):
        new = np.r_[True, ~(np.diff(v) == 0.0)]
    first = np.maximum.accumulate(np.where(new, idx, 0))
    return np.where(np.isfinite(v), idx - first + 1, 0), first


def _held_for(v: np.ndarray, min_rows: np.ndarray) -> np.ndarray:
    """Rows at which ``v`` has held one value for at least ``min_rows`` rows (a row's own
    threshold), and every later row of the same hold (causal: nothing after a row is read)."""
    count, first = _held(v)
    hit = count >= min_rows
    if not hit.any():
        return hit
    return pd.Series(hit).groupby(first).cummax().to_numpy(bool)


def _resume_after_glitch(flag: np.ndarray, v: np.ndarray) -> np.ndarray:
    """A flagged hold that breaks for at most ``_MAX_GLITCH`` samples and comes back to exactly
    the held value is flagged again from the returning row on (to the end of that hold)."""
    out = flag.copy()
    _, first = _held(v)
    n = v.size
    i = 0
    while True:
        ends = np.flatnonzero(out[i:] & ~np.r_[out[i + 1:], False])
        if ends.size == 0:
            return out
        i = i + int(ends[0])  # last row of a flagged block
        for j in range(i + 2, min(i + 2 + _MAX_GLITCH, n)):
            if v[j] == v[i]:
                out[j:][first[j:] == j] = True
                break
        i += 1
        if i >= n:
            return out


def _rail(v: np.ndarray, min_rows: int, spike: np.ndarray) -> np.ndarray:
    """Rows of ``v`` at a rail (see the module notes), decided at the row where the value has
    been held ``min_rows`` rows from what that row and the earlier ones show (the largest
    magnitude so far leaves out the ``spike`` rows)."""
    count, first = _held(v)
    mag = np.abs(v)
    top = np.maximum.accumulate(np.where(np.isfinite(mag) & ~spike, mag, 0.0))
    ok_hold = np.zeros(v.size, bool)  # indexed by the first row of a hold
    for d in np.flatnonzero(count == min_rows):
        a = int(first[d])
        before = mag[max(a - min_rows, 0): a]
        # (a dead axis held at 0 is no rail: it is left to the stuck-axis check; a hold with
        # fewer than min_rows finite samples before it shows no extreme)
        if (mag[d] > 0 and mag[d] >= 0.9 * top[d] and before.size == min_rows
                and np.all(before <= mag[d])):
            ok_hold[a] = True
    return (count >= min_rows) & ok_hold[first]


def _finite(v: np.ndarray) -> np.ndarray:
    return v[np.isfinite(v)]


def _structural_check(df: pd.DataFrame, source: str) -> None:
    rep = validate_frame(df, source)
    fatal = [e for e in rep.errors if "time_s" not in e]
    if fatal:
        raise RecordError("; ".join(fatal))


def _infinite_to_nan(df: pd.DataFrame) -> pd.DataFrame:
    """Copy of ``df`` with ±inf in the numeric sensor columns replaced by NaN."""
    bad = [c for c in _SENSOR_COLUMNS if c in df and pd.api.types.is_numeric_dtype(df[c])
           and np.isinf(df[c].to_numpy(float)).any()]
    if not bad:
        return df
    out = df.copy()
    for c in bad:
        v = out[c].to_numpy(float)
        out[c] = np.where(np.isinf(v), np.nan, v)
    return out


def _fill_rate(rate: np.ndarray, t: np.ndarray, ins_yaw: np.ndarray | None,
               ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Fill missing ``yaw_rate_dps`` samples causally (row 0 is never read: set to 0 when
    missing, not flagged).

    Returns the filled rate and the flagged rows per way of filling."""
    out = rate.copy()
    miss = ~np.isfinite(out)
    miss[0] = False
    out[0] = out[0] if np.isfinite(out[0]) else 0.0
    how = {"ins": np.zeros(out.size, bool), "hold": np.zeros(out.size, bool),
           "zero": np.zeros(out.size, bool)}
    if not miss.any():
        return out, how
    if ins_yaw is not None:  # the increment into the row: this row's and the previous INS yaw
        step = np.r_[np.nan, (np.diff(ins_yaw) + 180.0) % 360.0 - 180.0]
        with np.errstate(invalid="ignore", divide="ignore"):
            from_ins = step / np.r_[np.nan, np.diff(t)]
        use = miss & np.isfinite(from_ins)
        out[use] = from_ins[use]
        how["ins"] = use
    left = miss & ~how["ins"]
    idx = np.arange(out.size)
    src = np.maximum.accumulate(np.where(left, 0, idx))  # last earlier row with a rate
    how["hold"] = left & (src > 0)
    how["zero"] = left & (src == 0)
    out[how["hold"]] = out[src[how["hold"]]]
    out[how["zero"]] = 0.0
    return out, how


def _fill_ins_yaw(yaw: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fill missing ``ins_yaw_deg`` samples causally: held at the last value (the first value
    after a hole carries the change across it), before the first value held at that value (an
    increment of 0 into every row up to it).  Returns the filled yaw, the rows held after the
    first value and those before it."""
    miss = ~np.isfinite(yaw)
    out = yaw.copy()
    ok = np.flatnonzero(~miss)
    if not miss.any() or ok.size == 0:
        return out, np.zeros(yaw.size, bool), miss
    idx = np.arange(yaw.size)
    src = np.maximum.accumulate(np.where(miss, -1, idx))
    after = miss & (src >= 0)
    out[after] = yaw[src[after]]
    before = miss & (src < 0)
    out[before] = yaw[ok[0]]
    return out, after, before


def _reset_step(steps: deque[float], below_t: np.ndarray, cfg: CleanConfig) -> float:
    """Step given to a clock reset: the median of the latest kept steps (else of the steps
    inside the excursion, else ``min_gap_s``)."""
    if steps:
        return float(np.median(np.asarray(steps)))
    inner = np.diff(below_t)
    inner = inner[inner > 0]
    return float(np.median(inner)) if inner.size else cfg.min_gap_s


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
        Valid canonical record (strictly increasing time; unusable magnetometer samples NaN;
        heading-rate input filled).
    report : FaultReport
        Events with input-row positions, the input→cleaned row map, the restart boundaries
        and the usable rows.

    Raises
    ------
    RecordError
        Problems no cleaning can repair (missing columns, non-numeric data, unit errors, fewer
        than two usable timestamps).
    """
    cfg = config or CleanConfig()
    if isinstance(record, FlightRecord):
        df0, meta = record.data, dict(record.meta)
    else:  # a raw table; a reader may have left the file's metadata in its attrs
        df0, meta = record, dict(record.attrs.get("magheading_meta", {}))
    src = source or str(meta.get("source", "record"))
    df0 = df0.drop(columns=[c for c in df0.columns if str(c).startswith("_")])
    df0 = _infinite_to_nan(df0.reset_index(drop=True))
    _structural_check(df0, src)
    n_in = len(df0)
    rep = FaultReport(n_input=n_in)
    t_in = df0["time_s"].to_numpy(float)

    def add(kind: DataFault, rows: np.ndarray, action: str) -> None:
        for a, b in true_runs(np.isin(np.arange(n_in), rows)):
            rep.events.append(FaultEvent(kind, a, b, b - a + 1, float(t_in[a]), action))

    # --- timestamps (each row is decided when it arrives, from the rows kept before it) -----
    finite_t = np.isfinite(t_in)
    add(DataFault.NAN_TIME, np.flatnonzero(~finite_t), "row dropped")
    pos_dt = np.diff(t_in[finite_t])
    if not (pos_dt > 0).any():
        raise RecordError(f"{src}: fewer than two distinct finite timestamps")
    t = t_in.copy()
    keep = np.zeros(n_in, bool)
    dup: list[int] = []
    ooo: list[int] = []
    resets: list[int] = []
    last = -np.inf
    offset = 0.0
    steps: deque[float] = deque(maxlen=_STEP_WINDOW)  # the latest steps between kept rows
    below: list[int] = []  # rows of the current excursion below the last kept time
    for i in np.flatnonzero(finite_t):
        ti = t_in[i] + offset
        if ti > last:
            if np.isfinite(last):
                steps.append(ti - last)
            keep[i], t[i], last = True, ti, ti
            below = []
        elif ti == last:
            dup.append(int(i))
        else:
            below.append(int(i))
            if len(below) < cfg.reset_min_samples:
                ooo.append(int(i))
                continue
            # the time has stayed below the last kept time long enough: a clock reset
            step = _reset_step(steps, t_in[below], cfg)
            offset += last + step - ti
            ti = t_in[i] + offset
            steps.append(ti - last)
            keep[i], t[i], last = True, ti, ti
            resets.append(int(i))
            below = []
    add(DataFault.DUPLICATE_TIME, np.array(dup, int), "row dropped (same time as previous)")
    add(DataFault.OUT_OF_ORDER, np.array(ooo, int), "row dropped (time went backwards)")
    add(DataFault.TIME_RESET, np.array(resets, int),
        "clock reset: time re-based from here, estimator restarted")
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
    step_at = _trailing_step(tc)
    dt = np.r_[np.nan, np.diff(tc)]
    with np.errstate(invalid="ignore"):
        gap = dt > np.maximum(cfg.gap_factor * step_at, cfg.min_gap_s)
        irregular = ((dt < 0.5 * step_at) | (dt > 1.5 * step_at)) & ~gap
    add(DataFault.GAP, kept[gap], "gap kept as time; estimator restarted after it")
    add(DataFault.IRREGULAR_RATE, kept[irregular], "counted (filter uses the actual step)")
    boundaries: list[tuple[int, DataFault]] = [(int(i), DataFault.GAP)
                                               for i in np.flatnonzero(gap)]
    boundaries += [(int(row_map[i]), DataFault.TIME_RESET) for i in resets]

    # --- heading rate -------------------------------------------------------------------------
    ins = df["ins_yaw_deg"].to_numpy(float) if "ins_yaw_deg" in df else None
    if "yaw_rate_dps" in df:
        rate, how = _fill_rate(df["yaw_rate_dps"].to_numpy(float), tc, ins)
        add(DataFault.MISSING_RATE, kept[how["ins"]], "heading rate from ins_yaw_deg increments")
        add(DataFault.MISSING_RATE, kept[how["hold"]], "heading rate held at its last value")
        add(DataFault.MISSING_RATE, kept[how["zero"]], "heading rate 0 (no earlier rate)")
        df["yaw_rate_dps"] = rate
    elif ins is not None:
        yaw, after, before = _fill_ins_yaw(ins)
        add(DataFault.MISSING_RATE, kept[after], "ins_yaw_deg held (heading rate 0; the change "
            "across the hole is applied at its end)")
        add(DataFault.MISSING_RATE, kept[before],
            "ins_yaw_deg held at its first value (heading rate 0)")
        df["ins_yaw_deg"] = yaw

    # --- magnetometer and attitude ---------------------------------------------------------------
    mag = df[_MAG].to_numpy(float).copy()
    unusable = np.zeros(len(df), bool)
    miss = ~np.all(np.isfinite(mag), axis=1)
    add(DataFault.MISSING_MAG, kept[miss], "prediction only")
    unusable |= miss
    pr = df[_ATT].to_numpy(float)
    miss_att = ~np.all(np.isfinite(pr), axis=1)
    add(DataFault.MISSING_ATTITUDE, kept[miss_att], "magnetometer sample unused: prediction only")
    unusable |= miss_att
    # spikes: an axis far from the median of its last 5 samples (of the sensor's output)
    med5 = pd.DataFrame(mag).rolling(5, min_periods=3).median().to_numpy()
    with np.errstate(invalid="ignore"):
        spike_axes = np.abs(mag - med5) > cfg.spike_threshold_nT
    sat = np.zeros(len(df), bool)
    fin_step = step_at[np.isfinite(step_at) & (step_at > 0)]
    rail_rows = max(cfg.rail_min_samples, int(round(cfg.rail_min_s / float(np.median(fin_step))))
                    if fin_step.size else 0)
    for j in range(3):
        v = mag[:, j]
        with np.errstate(invalid="ignore"):
            if cfg.saturation_limit_nT is not None:
                sat |= np.abs(v) >= cfg.saturation_limit_nT
        sat |= _rail(v, rail_rows, spike_axes[:, j])
    sat &= ~miss
    add(DataFault.SATURATION, kept[sat], "sample at the rail: prediction only")
    unusable |= sat
    m_stuck = _rows_for(cfg.stuck_min_s, step_at)
    const_axes = np.column_stack([_resume_after_glitch(_held_for(mag[:, j], m_stuck), mag[:, j])
                                  for j in range(3)])
    with np.errstate(invalid="ignore"):
        moving = ~np.all(np.r_[[[False] * 3], np.diff(mag, axis=0) == 0.0], axis=1)
    stuck = np.any(const_axes, axis=1) & ~sat & ~miss
    stuck &= moving | np.all(const_axes, axis=1)
    for a, b in true_runs(stuck):
        axes = [_MAG[j] for j in range(3) if const_axes[a: b + 1, j].any()]
        add(DataFault.STUCK_AXIS, kept[a: b + 1],
            f"axis constant ({', '.join(axes)}): prediction only")
    unusable |= stuck
    m_frozen = _rows_for(cfg.frozen_min_s, step_at)
    frozen = _held_for(pr[:, 0], m_frozen) & _held_for(pr[:, 1], m_frozen)
    add(DataFault.FROZEN_ATTITUDE, kept[frozen],
        "attitude frozen: prediction only, estimator restarted after it")
    unusable |= frozen
    for _, b in true_runs(frozen):
        if b + 1 < len(df):
            boundaries.append((b + 1, DataFault.FROZEN_ATTITUDE))
    mag[unusable] = np.nan
    m_out = _rows_for(cfg.outage_restart_s, step_at, extra=0)
    for a, b in true_runs(unusable & ~frozen):
        if b + 1 < len(df) and b - a + 1 >= m_out[b + 1]:
            boundaries.append((b + 1, DataFault.MISSING_MAG))
    spike = np.any(spike_axes, axis=1) & ~unusable  # usable samples only
    add(DataFault.SPIKE, kept[spike], "left to the innovation gate")
    df[_MAG] = mag
    rep.events.sort(key=lambda e: (e.first_row, e.kind.value))
    rep.kept_rows = kept
    rep.row_map = row_map
    rep.boundaries = sorted({b: k for b, k in sorted(boundaries, reverse=True)}.items())
    rep.usable = ~unusable
    rep.empty_columns = tuple(c for c in (*_MAG, *_ATT)
                              if not np.isfinite(df0[c].to_numpy(float)).any())
    rep.constant_columns = tuple(c for c in (*_MAG, *_ATT)
                                 if _finite(df0[c].to_numpy(float)).size > 1
                                 and np.unique(_finite(df0[c].to_numpy(float))).size == 1)
    meta = {**meta, "source": src, "cleaned": True}
    try:
        cleaned = FlightRecord(df, meta)
    except RecordError as exc:
        raise RecordError(f"{src}: unusable after cleaning: {exc}") from exc
    return cleaned, rep
