"""Fault injection on canonical flight records (for the robustness suite and demonstrations).

Every injector takes a record (or the result of an earlier injection, so faults compose) and
returns a :class:`FaultyLog`: the modified table plus the ground-truth list of what was done
and where (rows of the *output* table).  The table is deliberately not wrapped in a
:class:`~magheading.record.FlightRecord`, because some faults (time going backwards, duplicated
timestamps) make it invalid as a canonical record; :func:`magheading.cleaning.clean_record` takes
it as it is.

Faults
------
``DROPOUT``       rows removed for a span (a logger dropout: a gap in ``time_s``); the heading rate
                  of the first row after the gap becomes the mean over the gap, as a delta-angle
                  INS output would be (SPEC §1).
``MISSING``       magnetometer samples set to NaN (the logger ran, the sensor did not answer).
``SPIKES``        isolated spikes of a given amplitude (10 µT by default) on one random axis.
``SATURATION``    magnetometer axes clipped at ±limit (a rail).
``STUCK_AXIS``    one magnetometer axis held at its value for a span.
``FROZEN_ATTITUDE`` pitch, roll and INS yaw held for a span (the heading rate reads zero and the
                  first row after the freeze carries the catch-up increment).
``TIME_JUMP``     every timestamp from a row on shifted by a constant (forward or backward); the
                  samples themselves are continuous.
``DUPLICATE_TIME`` rows repeated with the same timestamp.
``CARRIER_STEP``  the permanent field jumps (not a sensor fault: used to drive the filter's
                  divergence detection); truth columns follow.
"""

from __future__ import annotations

import enum
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from .record import FlightRecord

__all__ = [
    "FaultKind",
    "InjectedFault",
    "FaultyLog",
    "as_faulty",
    "inject_dropout",
    "inject_missing",
    "inject_spikes",
    "inject_saturation",
    "inject_stuck_axis",
    "inject_frozen_attitude",
    "inject_time_jump",
    "inject_duplicate_time",
    "inject_carrier_step",
    "inject",
    "REPORTED_AS",
    "FaultScore",
    "heading_error_deg",
    "score_faults",
]

_MAG = ("mag_x_nT", "mag_y_nT", "mag_z_nT")


class FaultKind(enum.StrEnum):
    """Kinds of injected faults."""

    DROPOUT = "dropout"
    MISSING = "missing"
    SPIKES = "spikes"
    SATURATION = "saturation"
    STUCK_AXIS = "stuck_axis"
    FROZEN_ATTITUDE = "frozen_attitude"
    TIME_JUMP = "time_jump"
    DUPLICATE_TIME = "duplicate_time"
    CARRIER_STEP = "carrier_step"


@dataclass(frozen=True)
class InjectedFault:
    """One injected fault (ground truth).

    Attributes
    ----------
    kind : FaultKind
    rows : tuple of int
        Affected rows of the faulty table (for ``DROPOUT``: the first row after the gap).
    start_time_s, end_time_s : float
        Span of the fault in the time of the *original* record, s.
    detail : dict
        Parameters (amplitude, axis, limit, offset …).
    """

    kind: FaultKind
    rows: tuple[int, ...]
    start_time_s: float
    end_time_s: float
    detail: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class FaultyLog:
    """A table with injected faults and the list of faults (ground truth).

    ``original_time_s`` holds, per row, the uncorrupted time of the sample (for scoring).
    """

    data: pd.DataFrame
    meta: dict[str, Any]
    faults: tuple[InjectedFault, ...] = ()

    @property
    def original_time_s(self) -> np.ndarray:
        return self.data["_orig_time_s"].to_numpy(float) if "_orig_time_s" in self.data else \
            self.data["time_s"].to_numpy(float)

    def table(self) -> pd.DataFrame:
        """The faulty table as a log would contain it (bookkeeping columns removed)."""
        return self.data.drop(columns=[c for c in self.data.columns if c.startswith("_")])

    def record(self) -> FlightRecord:
        """The table as a :class:`FlightRecord` (raises ``RecordError`` if it is invalid)."""
        return FlightRecord(self.table().reset_index(drop=True), dict(self.meta))


def as_faulty(log: FlightRecord | FaultyLog | pd.DataFrame) -> FaultyLog:
    """Wrap a record or table (no faults yet), keeping a copy of the original time."""
    if isinstance(log, FaultyLog):
        return log
    if isinstance(log, FlightRecord):
        df, meta = log.data, dict(log.meta)
    else:
        df, meta = log, {}
    df = df.reset_index(drop=True).copy()
    if "_orig_time_s" not in df:
        df["_orig_time_s"] = df["time_s"].to_numpy(float)
    return FaultyLog(df, meta, ())


def _span(df: pd.DataFrame, start_s: float, duration_s: float) -> np.ndarray:
    t = df["_orig_time_s"].to_numpy(float)
    idx = np.flatnonzero((t >= start_s) & (t < start_s + duration_s))
    if idx.size == 0:
        raise ValueError(f"fault span {start_s:g} s + {duration_s:g} s holds no sample")
    return idx


def _added(log: FaultyLog, df: pd.DataFrame, fault: InjectedFault,
           shift: tuple[int, int] | None = None) -> FaultyLog:
    """New log with ``fault`` appended; ``shift=(row, n)`` moves earlier faults' rows ≥ row by n."""
    old = list(log.faults)
    if shift is not None:
        at, n = shift
        moved = []
        for f in old:
            rows = tuple(r + n if r >= at else r for r in f.rows if n > 0 or r < at or r >= at - n)
            moved.append(InjectedFault(f.kind, rows, f.start_time_s, f.end_time_s, f.detail))
        old = moved
    return FaultyLog(df, log.meta, (*old, fault))


def inject_dropout(log: Any, start_s: float, duration_s: float = 10.0) -> FaultyLog:
    """Remove the rows of a span (a gap in time); see module notes for the heading rate."""
    log = as_faulty(log)
    df = log.data
    idx = _span(df, start_s, duration_s)
    after = int(idx[-1]) + 1
    if idx[0] == 0 or after >= len(df):
        raise ValueError("a dropout needs samples before and after it")
    out = df.copy()
    t = out["time_s"].to_numpy(float)
    if "yaw_rate_dps" in out:
        rate = out["yaw_rate_dps"].to_numpy(float)
        dt = np.diff(t[idx[0] - 1: after + 1])
        seg = rate[idx[0]: after + 1]
        out.loc[after, "yaw_rate_dps"] = float(np.sum(seg * dt) / np.sum(dt))
    out = out.drop(index=idx).reset_index(drop=True)
    row = int(idx[0])
    fault = InjectedFault(FaultKind.DROPOUT, (row,), float(df["_orig_time_s"].iloc[idx[0]]),
                          float(df["_orig_time_s"].iloc[after]), {"removed_rows": int(idx.size)})
    return _added(log, out, fault, shift=(row, -int(idx.size)))


def inject_missing(log: Any, start_s: float, duration_s: float = 10.0) -> FaultyLog:
    """Set the magnetometer to NaN over a span (rows kept)."""
    log = as_faulty(log)
    idx = _span(log.data, start_s, duration_s)
    out = log.data.copy()
    out.loc[idx, list(_MAG)] = np.nan
    t = out["_orig_time_s"].to_numpy(float)
    return _added(log, out, InjectedFault(FaultKind.MISSING, tuple(int(i) for i in idx),
                                          float(t[idx[0]]), float(t[idx[-1]])))


def inject_spikes(log: Any, rng: np.random.Generator, count: int = 10,
                  amplitude_nT: float = 10_000.0, start_s: float | None = None,
                  duration_s: float | None = None) -> FaultyLog:
    """Add ``count`` single-sample spikes of ±``amplitude_nT`` on a random axis each."""
    log = as_faulty(log)
    out = log.data.copy()
    n = len(out)
    if start_s is None:
        pool = np.arange(1, n - 1)
    else:
        pool = _span(out, start_s, duration_s if duration_s is not None else np.inf)
    rows = np.sort(rng.choice(pool, size=min(count, pool.size), replace=False))
    axes = rng.integers(0, 3, rows.size)
    signs = rng.choice([-1.0, 1.0], rows.size)
    for r, a, s in zip(rows, axes, signs, strict=True):
        out.loc[r, _MAG[a]] = out.loc[r, _MAG[a]] + s * amplitude_nT
    t = out["_orig_time_s"].to_numpy(float)
    return _added(log, out, InjectedFault(
        FaultKind.SPIKES, tuple(int(r) for r in rows), float(t[rows[0]]), float(t[rows[-1]]),
        {"amplitude_nT": amplitude_nT}))


def inject_saturation(log: Any, limit_nT: float, start_s: float = 0.0,
                      duration_s: float = np.inf) -> FaultyLog:
    """Clip every magnetometer axis to ±``limit_nT`` over a span."""
    log = as_faulty(log)
    idx = _span(log.data, start_s, duration_s)
    out = log.data.copy()
    mag = out.loc[idx, list(_MAG)].to_numpy(float)
    clipped = np.clip(mag, -limit_nT, limit_nT)
    hit = idx[np.any(clipped != mag, axis=1)]
    out.loc[idx, list(_MAG)] = clipped
    if hit.size == 0:
        raise ValueError(f"no sample reaches the saturation limit {limit_nT:g} nT")
    t = out["_orig_time_s"].to_numpy(float)
    return _added(log, out, InjectedFault(FaultKind.SATURATION, tuple(int(i) for i in hit),
                                          float(t[hit[0]]), float(t[hit[-1]]),
                                          {"limit_nT": limit_nT}))


def inject_stuck_axis(log: Any, start_s: float, duration_s: float = 30.0,
                      axis: int = 0) -> FaultyLog:
    """Hold one magnetometer axis (0 x, 1 y, 2 z) at its value at ``start_s``."""
    log = as_faulty(log)
    idx = _span(log.data, start_s, duration_s)
    out = log.data.copy()
    col = _MAG[axis]
    out.loc[idx, col] = float(out.loc[idx[0], col])
    t = out["_orig_time_s"].to_numpy(float)
    return _added(log, out, InjectedFault(FaultKind.STUCK_AXIS, tuple(int(i) for i in idx),
                                          float(t[idx[0]]), float(t[idx[-1]]), {"axis": axis}))


def inject_frozen_attitude(log: Any, start_s: float, duration_s: float = 20.0) -> FaultyLog:
    """Freeze the INS outputs (pitch, roll, yaw) over a span; the heading rate reads zero and
    the first row after the freeze carries the whole accumulated increment."""
    log = as_faulty(log)
    idx = _span(log.data, start_s, duration_s)
    out = log.data.copy()
    after = int(idx[-1]) + 1
    t = out["time_s"].to_numpy(float)
    if "yaw_rate_dps" in out and after < len(out):
        rate = out["yaw_rate_dps"].to_numpy(float)
        sl = slice(int(idx[0]) + 1, after + 1)
        total = float(np.sum(rate[sl] * np.diff(t[idx[0]: after + 1])))
        out.loc[idx[1:], "yaw_rate_dps"] = 0.0
        out.loc[after, "yaw_rate_dps"] = total / (t[after] - t[after - 1])
    for c in ("pitch_deg", "roll_deg", "ins_yaw_deg"):
        if c in out:
            out.loc[idx, c] = float(out.loc[idx[0], c])
    to = out["_orig_time_s"].to_numpy(float)
    return _added(log, out, InjectedFault(FaultKind.FROZEN_ATTITUDE,
                                          tuple(int(i) for i in idx), float(to[idx[0]]),
                                          float(to[idx[-1]])))


def inject_time_jump(log: Any, at_s: float, offset_s: float) -> FaultyLog:
    """Shift every timestamp from ``at_s`` on by ``offset_s`` (negative: time goes back)."""
    log = as_faulty(log)
    out = log.data.copy()
    to = out["_orig_time_s"].to_numpy(float)
    row = int(np.searchsorted(to, at_s))
    if not 0 < row < len(out):
        raise ValueError(f"time jump at {at_s:g} s is outside the record")
    t = out["time_s"].to_numpy(float).copy()
    t[row:] += offset_s
    out["time_s"] = t
    return _added(log, out, InjectedFault(FaultKind.TIME_JUMP, (row,), float(to[row]),
                                          float(to[row]), {"offset_s": offset_s}))


def inject_duplicate_time(log: Any, rng: np.random.Generator, count: int = 5) -> FaultyLog:
    """Repeat ``count`` random rows right after themselves (same timestamp, same values)."""
    log = as_faulty(log)
    df = log.data
    rows = np.sort(rng.choice(np.arange(1, len(df) - 1), size=count, replace=False))
    order = np.sort(np.r_[np.arange(len(df)), rows])
    out = df.iloc[order].reset_index(drop=True)
    dup_pos = tuple(int(r + i + 1) for i, r in enumerate(rows))
    fault = InjectedFault(FaultKind.DUPLICATE_TIME, dup_pos,
                          float(df["_orig_time_s"].iloc[rows[0]]),
                          float(df["_orig_time_s"].iloc[rows[-1]]))
    faults = []
    for f in log.faults:  # earlier rows move down by the duplicates inserted before them
        moved = tuple(int(r + np.searchsorted(rows, r, side="left")) for r in f.rows)
        faults.append(InjectedFault(f.kind, moved, f.start_time_s, f.end_time_s, f.detail))
    return FaultyLog(out, log.meta, (*faults, fault))


def inject_carrier_step(log: Any, at_s: float, step_nT: Sequence[float]) -> FaultyLog:
    """Add a permanent-field step ``step_nT`` (3,) to the magnetometer from ``at_s`` on."""
    log = as_faulty(log)
    out = log.data.copy()
    to = out["_orig_time_s"].to_numpy(float)
    idx = np.flatnonzero(to >= at_s)
    if idx.size == 0:
        raise ValueError(f"carrier step at {at_s:g} s is after the record's end")
    step = np.asarray(step_nT, float)
    for j, c in enumerate(_MAG):
        out.loc[idx, c] = out.loc[idx, c].to_numpy(float) + step[j]
    for j, c in enumerate(("true_P_nT", "true_Q_nT", "true_R_nT")):
        if c in out:
            out.loc[idx, c] = out.loc[idx, c].to_numpy(float) + step[j]
    return _added(log, out, InjectedFault(FaultKind.CARRIER_STEP, (int(idx[0]),),
                                          float(to[idx[0]]), float(to[idx[0]]),
                                          {"step_nT": step.tolist()}))


def inject(log: Any, specs: Sequence[tuple[FaultKind | str, dict[str, Any]]],
           rng: np.random.Generator) -> FaultyLog:
    """Apply several faults in order: ``specs`` is a list of ``(kind, keyword arguments)``.

    Span-based faults are placed in the *original* time, so their order does not matter except
    for faults that remove or insert rows (their row lists are kept consistent).
    """
    funcs: dict[FaultKind, Callable[..., FaultyLog]] = {
        FaultKind.DROPOUT: inject_dropout,
        FaultKind.MISSING: inject_missing,
        FaultKind.SATURATION: inject_saturation,
        FaultKind.STUCK_AXIS: inject_stuck_axis,
        FaultKind.FROZEN_ATTITUDE: inject_frozen_attitude,
        FaultKind.TIME_JUMP: inject_time_jump,
        FaultKind.CARRIER_STEP: inject_carrier_step,
    }
    out = as_faulty(log)
    for kind, kw in specs:
        k = FaultKind(kind)
        if k is FaultKind.SPIKES:
            out = inject_spikes(out, rng, **kw)
        elif k is FaultKind.DUPLICATE_TIME:
            out = inject_duplicate_time(out, rng, **kw)
        else:
            out = funcs[k](out, **kw)
    return out


#: Which reported kinds (:class:`magheading.cleaning.DataFault` values) count as reporting a fault.
REPORTED_AS: dict[FaultKind, tuple[str, ...]] = {
    FaultKind.DROPOUT: ("gap",),
    FaultKind.MISSING: ("missing_mag",),
    FaultKind.SPIKES: ("spike", "gated"),
    FaultKind.SATURATION: ("saturation",),
    FaultKind.STUCK_AXIS: ("stuck_axis",),
    FaultKind.FROZEN_ATTITUDE: ("frozen_attitude",),
    FaultKind.TIME_JUMP: ("gap", "time_reset", "out_of_order"),
    FaultKind.DUPLICATE_TIME: ("duplicate_time",),
    FaultKind.CARRIER_STEP: ("divergence",),
}


@dataclass(frozen=True)
class FaultScore:
    """How one injected fault was handled (scored against the truth columns).

    Attributes
    ----------
    fault : InjectedFault
    reported_fraction : float
        Fraction of the fault's rows (±2 rows) flagged with a matching kind.
    max_error_after_deg : float
        Largest |heading error| from the fault's end to the end of the log, degrees.
    recovery_s : float
        Time from the fault's end until |error| ≤ 2σ holds for ``hold_s`` (inf: never).
    """

    fault: InjectedFault
    reported_fraction: float
    max_error_after_deg: float
    recovery_s: float

    @property
    def reported(self) -> bool:
        return self.reported_fraction > 0.0


def heading_error_deg(log: FaultyLog, frame: pd.DataFrame) -> np.ndarray:
    """Heading error (estimate − truth), wrapped to (−180, 180], degrees, one per row."""
    truth = log.data["true_heading_mag_deg"].to_numpy(float)
    return (frame["heading_mag_deg"].to_numpy(float) - truth + 180.0) % 360.0 - 180.0


def score_faults(log: FaultyLog, frame: pd.DataFrame, hold_s: float = 5.0) -> list[FaultScore]:
    """Score every injected fault of ``log`` against a robust estimate ``frame``.

    ``frame`` must have one row per row of ``log.data`` and the ``fault`` column of
    :func:`magheading.robust.estimate_robust`.
    """
    if len(frame) != len(log.data):
        raise ValueError(f"frame has {len(frame)} rows for {len(log.data)} input rows")
    err = np.abs(heading_error_deg(log, frame))
    sig = frame["heading_mag_sigma_deg"].to_numpy(float)
    t = log.original_time_s
    labels = [set(s.split(",")) if s else set() for s in frame["fault"]]
    n = len(frame)
    out = []
    for f in log.faults:
        want = set(REPORTED_AS[f.kind])
        rows = np.asarray(f.rows, int)
        hit = 0
        for r in rows:
            near = range(max(0, r - 2), min(n, r + 3))
            hit += any(labels[j] & want for j in near)
        if f.kind is FaultKind.CARRIER_STEP:  # detection comes one or two NIS windows later
            hit = int(any(labels[j] & want for j in range(rows[0], min(n, rows[0] + 400))))
        frac = hit / max(rows.size, 1)
        after = t >= f.end_time_s
        max_err = float(np.nanmax(err[after])) if after.any() else float("nan")
        inside = (err <= 2.0 * sig) & after
        rec = np.inf
        idx = np.flatnonzero(after)
        for i in idx:
            if not inside[i]:
                continue
            j = np.flatnonzero(after & (t <= t[i] + hold_s))
            j = j[j >= i]
            if inside[j].all():
                rec = float(t[i] - f.end_time_s)
                break
        out.append(FaultScore(f, frac, max_err, rec))
    return out


#: Faults of the suite (issue 7) with, for each, the stated bound on the heading error over the
#: rest of the flight after the fault (degrees) and the time allowed, after the fault's end, to
#: get back within 2σ of the truth and stay there for 5 s (s).  Stated for the default
#: (anchored) estimator on the bundled S-turn flights of 4 minutes, faults after the 120-s start
#: window.  Measured on seeds 11–14 (``magheading faults --seed N``): after an interruption the
#: filter keeps its coefficients, re-derives the heading from the magnetometer and is within
#: 0.1–0.4° (and within 2σ) at once; a carrier-field step costs 4–6° until the NIS run test
#: restarts the filter and 10–12 s to get back within 2σ; the combined case 0.2–0.4°.
INTERRUPTION_BOUND_DEG = 1.0
INTERRUPTION_RECOVERY_S = 10.0
SUITE: tuple[tuple[str, list[tuple[str, dict[str, Any]]], float, float], ...] = (
    ("dropout 10 s", [("dropout", {"start_s": 160.0, "duration_s": 10.0})],
     INTERRUPTION_BOUND_DEG, INTERRUPTION_RECOVERY_S),
    ("missing 10 s", [("missing", {"start_s": 160.0, "duration_s": 10.0})],
     INTERRUPTION_BOUND_DEG, INTERRUPTION_RECOVERY_S),
    ("spikes 10 µT", [("spikes", {"count": 10, "start_s": 150.0})], 0.5, 10.0),
    ("saturation", [("saturation", {"limit_nT": 56500.0, "start_s": 150.0})],
     INTERRUPTION_BOUND_DEG, 15.0),
    ("stuck axis 30 s", [("stuck_axis", {"start_s": 160.0, "duration_s": 30.0, "axis": 1})],
     INTERRUPTION_BOUND_DEG, INTERRUPTION_RECOVERY_S),
    ("frozen attitude 20 s", [("frozen_attitude", {"start_s": 160.0, "duration_s": 20.0})],
     INTERRUPTION_BOUND_DEG, INTERRUPTION_RECOVERY_S),
    ("time jump +30 s", [("time_jump", {"at_s": 170.0, "offset_s": 30.0})],
     INTERRUPTION_BOUND_DEG, INTERRUPTION_RECOVERY_S),
    ("time jump -50 s", [("time_jump", {"at_s": 170.0, "offset_s": -50.0})],
     INTERRUPTION_BOUND_DEG, INTERRUPTION_RECOVERY_S),
    ("duplicate times", [("duplicate_time", {"count": 5})], 0.5, 10.0),
    ("carrier step 3 µT", [("carrier_step", {"at_s": 170.0, "step_nT": [3000.0, -2000.0, 1000.0]})],
     10.0, 30.0),
    ("combined", [("dropout", {"start_s": 150.0, "duration_s": 10.0}),
                  ("stuck_axis", {"start_s": 175.0, "duration_s": 15.0, "axis": 2}),
                  ("spikes", {"count": 5, "start_s": 150.0}),
                  ("time_jump", {"at_s": 200.0, "offset_s": -20.0})], 2.0, 15.0),
)


@dataclass(frozen=True)
class SuiteRow:
    """One line of the fault-suite table."""

    name: str
    survived: bool
    one_row_per_sample: bool
    reported: bool
    max_error_after_deg: float
    bound_deg: float
    recovery_s: float
    recovery_limit_s: float
    message: str = ""

    @property
    def passed(self) -> bool:
        return (self.survived and self.one_row_per_sample and self.reported
                and self.max_error_after_deg <= self.bound_deg
                and self.recovery_s <= self.recovery_limit_s)


def run_suite(record: FlightRecord, rng: np.random.Generator, options: Any = None,
              cases: Sequence[tuple[str, list[tuple[str, dict[str, Any]]], float, float]] = SUITE,
              ) -> list[SuiteRow]:
    """Inject each case of ``cases`` into ``record``, run the robust estimator and score it."""
    from .robust import estimate_robust

    rows = []
    for name, specs, bound, limit in cases:
        try:
            log = inject(record, specs, rng)
            frame, _ = estimate_robust(log.data, options)
            scores = score_faults(log, frame)
        except Exception as exc:  # the suite reports crashes instead of stopping on them
            rows.append(SuiteRow(name, False, False, False, np.nan, bound, np.inf, limit,
                                 f"{type(exc).__name__}: {exc}"))
            continue
        rows.append(SuiteRow(
            name, True, len(frame) == len(log.data), all(s.reported for s in scores),
            max(s.max_error_after_deg for s in scores), bound,
            max(s.recovery_s for s in scores), limit))
    return rows


def bad_inputs(record: FlightRecord) -> list[tuple[str, pd.DataFrame]]:
    """Tables that no cleaning can repair (each must be rejected with a clear message)."""
    d = record.data.reset_index(drop=True)
    out = [("missing mag_z_nT", d.drop(columns=["mag_z_nT"])),
           ("no heading-rate column", d.drop(columns=[c for c in ("yaw_rate_dps", "ins_yaw_deg")
                                                      if c in d])),
           ("magnetometer in µT", d.assign(mag_x_nT=d.mag_x_nT / 1e3, mag_y_nT=d.mag_y_nT / 1e3,
                                           mag_z_nT=d.mag_z_nT / 1e3)),
           ("text in pitch_deg", d.assign(pitch_deg=d.pitch_deg.astype(object).where(
               d.index != 3, "n/a"))),
           ("one row", d.iloc[:1]),
           ("all timestamps NaN", d.assign(time_s=np.nan)),
           ("all timestamps equal", d.assign(time_s=0.0)),
           ("magnetometer all NaN", d.assign(mag_x_nT=np.nan))]
    return out


def try_bad_inputs(record: FlightRecord, options: Any = None) -> list[tuple[str, bool, str]]:
    """Run the robust estimator on :func:`bad_inputs`: ``(name, rejected cleanly, message)``."""
    from .record import RecordError
    from .robust import estimate_robust

    out = []
    for name, df in bad_inputs(record):
        try:
            estimate_robust(df, options)
        except RecordError as exc:
            out.append((name, bool(str(exc)), str(exc)))
            continue
        except Exception as exc:
            out.append((name, False, f"{type(exc).__name__}: {exc}"))
            continue
        out.append((name, False, "accepted"))
    return out
