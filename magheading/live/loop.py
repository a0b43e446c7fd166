"""The live loop: canonical rows → the engine's streaming path → estimate log, health, outputs.

Inputs
------
:class:`StreamInputs` turns canonical rows into :class:`~magheading.estimation.engine.Sample`
exactly as :func:`magheading.estimation.inputs.prepare_inputs` does for a whole record (same
unit conversions, interval rates of pitch and roll, NaN handling, field prior from
:func:`~magheading.estimation.inputs.field_prior` at the row's position and the date of the
first row, known increments of declination, inclination and field), so that the batch
``estimate`` of the estimate log's input columns gives the live rows again.  The field model is
evaluated once per distinct position (the source moves the position on in steps).  A source
faster than ``FilterConfig.max_update_rate_hz`` goes through
:class:`~magheading.estimation.ratelimit.BlockStream`, the sample-by-sample form of the update-rate
limit that ``estimate`` applies: updates on causal block means, every row the last block's
estimate propagated to it (its state is saved with the checkpoint).

Health (the rule heading out obeys)
-----------------------------------
:func:`assess_health` is the one place that decides "health ok".  Now (documented, small): the
anchored filter is past its start window; σ of heading ≤ ``max_heading_sigma_deg``; over the
last ``window_s`` seconds at least ``min_updates`` measurements, the mean NIS (each clipped at
the gate) within ``max(χ²_{1−α}(3n)/n, nis_limit_factor·3)`` and the share of gated
measurements ≤ ``max_gated_share`` — the statistics of
:mod:`magheading.analysis.health`, computed over a sliding window.  When the engine reports a
health of its own (an attribute ``health`` of :class:`~magheading.estimation.engine.UpdateInfo`
with ``ok``/``reason``), it is combined here (both must be ok).

The estimate log (crash-safe)
-----------------------------
One CSV: a ``# magheading-meta: {json}`` line (settings, filter configuration, autopilot), a
header, then one row per magnetometer sample with the canonical **input** columns (written with
round-trip precision) and the estimate columns of :mod:`magheading.estimation.output` plus
``health_ok``, ``health``, ``nis_window``, ``gated_share_window``.  Each row is flushed as it is
written.  Beside it, ``<log>.state.json`` (written atomically every ``checkpoint_s`` and at
the end) holds the engine's :class:`~magheading.estimation.engine.FilterState`, the input
builder's state and how many rows and bytes of the log it covers.  On restart the rows after
the saved state are run through the engine again from their input columns (they must give the
logged estimates), a torn last line is cut, and the loop continues: no row written before a
crash is lost or duplicated.  The log itself is a canonical record: ``magheading estimate`` reads
it.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import date, datetime
from pathlib import Path
from typing import Any

import numpy as np

from ..estimation.config import FilterConfig, FilterKind
from ..estimation.engine import Engine, FilterState, Sample, UpdateInfo
from ..estimation.inputs import FieldPrior, FilterInputs, field_prior
from ..estimation.layout import FIELD, HEADING, INCLINATION, INDUCED, PERMANENT, StateLayout
from ..estimation.output import COEFF_COLUMNS, optional_state_columns
from ..estimation.ratelimit import BlockStream
from ..frames import wrap_angle
from .source import INPUT_COLUMNS, InputRow

__all__ = [
    "HealthRule",
    "Health",
    "HealthMonitor",
    "assess_health",
    "LoopSettings",
    "LiveUpdate",
    "LiveLogError",
    "StreamInputs",
    "LiveEstimator",
    "estimate_columns",
    "state_path_for",
    "config_to_dict",
    "config_from_dict",
]

_META_PREFIX = "# magheading-meta: "
_STATE_FORMAT = 1


class LiveLogError(ValueError):
    """An estimate log or saved state that cannot be resumed (names the file and why)."""


# ----------------------------------------------------------------------------- config I/O
def config_to_dict(config: FilterConfig) -> dict[str, Any]:
    """JSON-ready dictionary of a filter configuration."""
    d = dataclasses.asdict(config)
    d["kind"] = config.kind.value
    return d


def config_from_dict(d: dict[str, Any]) -> FilterConfig:
    """Inverse of :func:`config_to_dict`."""
    kw = dict(d)
    kw["kind"] = FilterKind(kw["kind"])
    for name in ("induced_prior", "permanent_prior_nT"):
        kw[name] = tuple(kw[name])
    return FilterConfig(**kw)


# ----------------------------------------------------------------------------- health
@dataclass(frozen=True)
class HealthRule:
    """When the estimate counts as healthy (see the module docstring).

    Attributes
    ----------
    window_s : float
        Sliding window of the NIS statistics, s.
    nis_alpha : float
        Tail probability of the χ² bound of the window's mean NIS.
    nis_limit_factor : float
        The bound is at least this many times the measurement dimension.
    max_gated_share : float
        Largest share of gated measurements in the window.
    min_updates : int
        Fewest measurements in the window.
    max_heading_sigma_deg : float
        Largest σ of heading, deg.
    allow_start_window : bool
        Count the anchored filter's start window (plain EKF outputs) as healthy (default no).
    """

    window_s: float = 10.0
    nis_alpha: float = 1e-3
    nis_limit_factor: float = 6.0
    max_gated_share: float = 0.3
    min_updates: int = 5
    max_heading_sigma_deg: float = 2.0
    allow_start_window: bool = False

    def __post_init__(self) -> None:
        if not (self.window_s > 0 and 0 < self.nis_alpha < 1 and self.nis_limit_factor > 0):
            raise ValueError("HealthRule: window_s > 0, 0 < nis_alpha < 1, nis_limit_factor > 0")
        if not 0 < self.max_gated_share <= 1 or self.min_updates < 1:
            raise ValueError("HealthRule: 0 < max_gated_share <= 1, min_updates >= 1")
        if not self.max_heading_sigma_deg > 0:
            raise ValueError("HealthRule.max_heading_sigma_deg must be > 0")


@dataclass(frozen=True)
class Health:
    """Health of one output row.

    Attributes
    ----------
    ok : bool
    reason : str
        ``"ok"`` or why not (``;``-separated).
    nis_window : float
        Mean clipped NIS over the window (NaN without measurements).
    gated_share : float
        Share of gated measurements in the window.
    updates : int
        Measurements in the window.
    """

    ok: bool
    reason: str
    nis_window: float
    gated_share: float
    updates: int


@functools.lru_cache(maxsize=4096)
def _nis_bound(n: int, alpha: float, factor: float, dof: int = 3) -> float:
    from scipy.stats import chi2

    return max(float(chi2.ppf(1.0 - alpha, dof * n)) / n, factor * dof)


def assess_health(rule: HealthRule, info: UpdateInfo, state: FilterState, warmup: bool,
                  nis_window: float, gated_share: float, updates: int) -> Health:
    """The health rule (the single place that decides whether the estimate may go out).

    Parameters
    ----------
    rule : HealthRule
    info : UpdateInfo
        The engine's record of this sample (its ``health``, once the engine reports one, is
        combined here).
    state : FilterState
        After the sample.
    warmup : bool
        The row was produced inside the anchored filter's start window (its output is the
        plain EKF's, even at the window's last sample, after which the state is the fit).
    nis_window, gated_share, updates
        Window statistics (:class:`HealthMonitor`).
    """
    why: list[str] = []
    if (warmup or state.in_start_window) and not rule.allow_start_window:
        why.append("start window")
    sig = float(info.sigma[HEADING])
    if not (np.all(np.isfinite(info.x)) and math.isfinite(sig)):
        why.append("estimate not finite")
    elif math.degrees(sig) > rule.max_heading_sigma_deg:
        why.append(f"heading sigma {math.degrees(sig):.3g} deg")
    if updates < rule.min_updates:
        why.append(f"{updates} updates in window")
    else:
        bound = _nis_bound(updates, rule.nis_alpha, rule.nis_limit_factor)
        if nis_window > bound:
            why.append(f"NIS {nis_window:.3g} > {bound:.3g}")
        if gated_share > rule.max_gated_share:
            why.append(f"gated share {gated_share:.2f}")
    engine_health = getattr(info, "health", None)  # hook: the engine's own health, when it has one
    if engine_health is not None and not bool(getattr(engine_health, "ok", True)):
        why.append(f"engine: {getattr(engine_health, 'reason', 'not ok')}")
    return Health(not why, "ok" if not why else "; ".join(why), nis_window, gated_share, updates)


class HealthMonitor:
    """Sliding-window NIS statistics of the update records, and :func:`assess_health`."""

    def __init__(self, rule: HealthRule, gate: float) -> None:
        self.rule = rule
        self.gate = gate if math.isfinite(gate) else math.inf
        self._win: deque[tuple[float, float, bool]] = deque()
        self._sum = 0.0
        self._gated = 0

    def update(self, t_s: float, info: UpdateInfo, state: FilterState,
               warmup: bool = False) -> Health:
        if info.used:
            v = min(float(info.nis), self.gate)
            self._win.append((t_s, v, bool(info.gated)))
            self._sum += v
            self._gated += bool(info.gated)
        lo = t_s - self.rule.window_s
        while self._win and self._win[0][0] <= lo:
            _, v, g = self._win.popleft()
            self._sum -= v
            self._gated -= g
        n = len(self._win)
        mean = self._sum / n if n else math.nan
        share = self._gated / n if n else 0.0
        return assess_health(self.rule, info, state, warmup, mean, share, n)

    def to_dict(self) -> dict[str, Any]:
        return {"window": [list(w) for w in self._win]}

    def restore(self, d: dict[str, Any]) -> None:
        self._win = deque((float(t), float(v), bool(g)) for t, v, g in d.get("window", []))
        self._sum = sum(v for _, v, _ in self._win)
        self._gated = sum(g for _, _, g in self._win)


# ----------------------------------------------------------------------------- inputs
def _parse_date(iso: str) -> date:
    return datetime.fromisoformat(str(iso).replace("Z", "+00:00")).date()


class StreamInputs:
    """Canonical rows → engine samples, the streaming twin of ``prepare_inputs``.

    Parameters
    ----------
    field_model : str
        ``auto``, ``wmm2025`` or ``igrf14``.
    anomaly : AnomalyGrid, optional
        Crustal anomaly added to the main field (as ``prepare_inputs`` does).
    """

    def __init__(self, field_model: str = "auto", anomaly: Any = None) -> None:
        self.field_model = field_model
        self.anomaly = anomaly
        self.date: date | None = None
        self._prev: tuple[float, float, float, float, float, float] | None = None  # t p r D I T
        self._cache: dict[tuple[float, float, float], tuple[float, float, float]] = {}
        self.field_calls = 0

    def prior_at(self, lat: float, lon: float, alt: float) -> tuple[float, float, float]:
        """Declination, inclination (rad) and total field (nT) at a position (cached)."""
        key = (lat, lon, alt)
        hit = self._cache.get(key)
        if hit is None:
            assert self.date is not None
            fp = field_prior(np.array([lat]), np.array([lon]), np.array([alt]), self.date,
                             self.field_model, self.anomaly)
            hit = (float(fp.declination_rad[0]), float(fp.inclination_rad[0]),
                   float(fp.total_nT[0]))
            self.field_calls += 1
            if len(self._cache) > 256:
                self._cache.clear()
            self._cache[key] = hit
        return hit

    @property
    def started(self) -> bool:
        return self._prev is not None

    def sample(self, row: InputRow) -> tuple[Sample, tuple[float, float, float]]:
        """The engine sample of a row and the field prior ``(D, I, T)`` there."""
        if self.date is None:
            self.date = _parse_date(row.time_utc)
        t = row.time_boot_s
        pitch = float(np.radians(row.pitch_deg))
        roll = float(np.radians(row.roll_deg))
        prior = self.prior_at(row.lat_deg, row.lon_deg, row.alt_m)
        mag = np.array([row.mag_x_nT, row.mag_y_nT, row.mag_z_nT], float)
        if self._prev is None:
            dt = 0.0
            rates = np.zeros(3)
            inc = np.zeros(3)
        else:
            t0, p0, r0, d0, i0, f0 = self._prev
            dt = t - t0
            yaw_rate = float(np.radians(row.yaw_rate_dps))
            pr = float(wrap_angle(pitch - p0)) / dt if dt > 0 else 0.0
            rr = float(wrap_angle(roll - r0)) / dt if dt > 0 else 0.0
            # the lag term's pitch/roll rates: this interval's (as prepare_inputs does)
            rates = np.array([yaw_rate if math.isfinite(yaw_rate) else 0.0,
                              pr if math.isfinite(pr) else 0.0,
                              rr if math.isfinite(rr) else 0.0])
            inc = np.array([-float(wrap_angle(prior[0] - d0)), prior[1] - i0, prior[2] - f0])
        self._prev = (t, pitch, roll, *prior)
        if not (math.isfinite(pitch) and math.isfinite(roll)):
            mag[:] = np.nan
            pitch = roll = 0.0
        return Sample(mag, pitch, roll, rates, dt, inc), prior

    def first_inputs(self, sample: Sample, prior: tuple[float, float, float]) -> FilterInputs:
        """One-row :class:`FilterInputs` of the first sample (for the engine's prior)."""
        one = np.ones(1)
        return FilterInputs(
            time_s=np.zeros(1), dt_s=np.zeros(1), mag_nT=np.asarray(sample.mag_nT)[None, :],
            pitch_rad=one * sample.pitch_rad, roll_rad=one * sample.roll_rad,
            rates_rad_s=np.zeros((1, 3)), increments=np.zeros((1, 3)),
            prior=FieldPrior(one * prior[0], one * prior[1], one * prior[2], self.field_model))

    def to_dict(self) -> dict[str, Any]:
        return {"date": None if self.date is None else self.date.isoformat(),
                "prev": None if self._prev is None else list(self._prev)}

    def restore(self, d: dict[str, Any]) -> None:
        self.date = None if d.get("date") is None else date.fromisoformat(d["date"])
        prev = d.get("prev")
        self._prev = None if prev is None else tuple(float(v) for v in prev)  # type: ignore[assignment]


# ----------------------------------------------------------------------------- outputs
def estimate_columns(layout: StateLayout) -> tuple[str, ...]:
    """Estimate columns of the live log for a state layout (those of the estimate table)."""
    cols = ["time_s", "heading_mag_deg", "heading_mag_sigma_deg", "heading_deg",
            "declination_deg", "inclination_deg", "inclination_sigma_deg", "field_nT",
            "field_sigma_nT", *COEFF_COLUMNS, *(f"{c}_sigma" for c in COEFF_COLUMNS), "nis",
            "gated", "warmup"]
    cols += [c for name, _, _ in optional_state_columns(layout) for c in (name, f"{name}_sigma")]
    return (*cols, "health_ok", "health", "nis_window", "gated_share_window")


@dataclass(frozen=True)
class LiveUpdate:
    """What the loop produced for one magnetometer sample.

    Attributes
    ----------
    index : int
        Row number in the estimate log (0-based).
    row : InputRow
    time_s : float
        Time since the log's first row, s.
    x, sigma : ndarray (n,)
        Estimate and σ after the sample (engine units: rad, nT).
    declination_rad : float
    heading_mag_rad, heading_true_rad, heading_sigma_rad : float
        Magnetic and true heading (wrapped to [0, 2π)) and σ of heading, rad.
    info : UpdateInfo
    health : Health
    warmup : bool
        Inside the anchored filter's start window.
    layout : StateLayout
    """

    index: int
    row: InputRow
    time_s: float
    x: np.ndarray
    sigma: np.ndarray
    declination_rad: float
    heading_mag_rad: float
    heading_true_rad: float
    heading_sigma_rad: float
    info: UpdateInfo
    health: Health
    warmup: bool
    layout: StateLayout


@dataclass(frozen=True)
class LoopSettings:
    """The live loop's settings.

    Attributes
    ----------
    checkpoint_s : float
        Interval between saved states, s of log time (resume replays at most this much).
    health : HealthRule
    field_model : str
    """

    checkpoint_s: float = 10.0
    health: HealthRule = field(default_factory=HealthRule)
    field_model: str = "auto"

    def __post_init__(self) -> None:
        if not self.checkpoint_s > 0:
            raise ValueError("LoopSettings.checkpoint_s must be > 0")


def state_path_for(log_path: str | Path) -> Path:
    """The saved-state file beside an estimate log."""
    p = Path(log_path)
    return p.with_name(p.name + ".state.json")


def _fmt(v: Any) -> str:
    if isinstance(v, bool | np.bool_):
        return "True" if v else "False"
    if isinstance(v, str):
        return v
    return repr(float(v))


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


class LiveEstimator:
    """The engine's streaming path with the crash-safe estimate log (see the module docstring).

    Parameters
    ----------
    log_path : path
        Estimate log (CSV).  An existing log is resumed (its configuration must match).
    config : FilterConfig
        Filter tuning (``init_samples`` must be 1: the live loop is causal).
    settings : LoopSettings
    meta : dict, optional
        Extra metadata for a new log (autopilot, source settings ...).
    anomaly : AnomalyGrid, optional
    on_event : callable, optional
        ``on_event(kind, message)`` for notes (resume, checkpoints); library code never prints.
    """

    def __init__(self, log_path: str | Path, config: FilterConfig | None = None,
                 settings: LoopSettings | None = None, meta: dict[str, Any] | None = None,
                 anomaly: Any = None,
                 on_event: Callable[[str, str], None] | None = None) -> None:
        self.config = config or FilterConfig()
        if self.config.init_samples != 1:
            raise ValueError("the live loop is causal: FilterConfig.init_samples must be 1")
        self.settings = settings or LoopSettings()
        self.path = Path(log_path)
        self.state_path = state_path_for(self.path)
        self.engine = Engine(self.config)
        self.layout = self.engine.layout
        self.inputs = StreamInputs(self.settings.field_model, anomaly)
        self.health = HealthMonitor(self.settings.health, self.engine.gate)
        self.columns = (*INPUT_COLUMNS, *estimate_columns(self.layout))
        self._on_event = on_event or (lambda kind, msg: None)
        self.stream: BlockStream | None = None  # the engine state and the update-rate blocks
        self.rows = 0
        self.t0_boot: float | None = None
        self.last_row: InputRow | None = None
        self._last_ckpt_t = -math.inf
        self._meta = {"format": "magheading-live-log", "version": _STATE_FORMAT,
                      "filter_config": config_to_dict(self.config),
                      "field_model": self.settings.field_model, **(meta or {})}
        self.resumed_rows = 0
        self._fh = self._open()

    # ------------------------------------------------------------------ log file
    def _open(self) -> Any:
        if self.path.exists() and self.path.stat().st_size > 0:
            self._resume()
            return open(self.path, "a", newline="")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fh = open(self.path, "w", newline="")
        fh.write(_META_PREFIX + json.dumps(self._meta, default=str) + "\n")
        fh.write(",".join(self.columns) + "\n")
        fh.flush()
        return fh

    def _resume(self) -> None:
        with open(self.path, "rb") as fh:
            data = fh.read()
        cut = data.rfind(b"\n") + 1
        if cut < len(data):
            with open(self.path, "r+b") as fh:
                fh.truncate(cut)
            self._on_event("resume", f"{self.path}: cut a torn last line ({len(data) - cut} B)")
            data = data[:cut]
        lines = data.decode().splitlines(keepends=True)
        if len(lines) < 2 or not lines[0].startswith(_META_PREFIX):
            raise LiveLogError(f"{self.path}: not a live estimate log (no meta line and header)")
        meta = json.loads(lines[0][len(_META_PREFIX):])
        if meta.get("filter_config") != json.loads(json.dumps(self._meta["filter_config"])):
            raise LiveLogError(f"{self.path}: written with another filter configuration; "
                               "use a new --log or the same settings")
        if meta.get("field_model") != self.settings.field_model:
            raise LiveLogError(f"{self.path}: written with field model "
                               f"{meta.get('field_model')!r}, not {self.settings.field_model!r}")
        header = lines[1].rstrip("\n").split(",")
        if tuple(header) != self.columns:
            raise LiveLogError(f"{self.path}: its columns are not those of this filter layout")
        self._meta = meta
        body = lines[2:]
        offsets = np.cumsum([len(lines[0].encode()) + len(lines[1].encode())]
                            + [len(b.encode()) for b in body])
        start = 0
        saved = self._read_state()
        if saved is not None:
            n, nbytes = int(saved["rows"]), int(saved["bytes"])
            if n <= len(body) and int(offsets[n]) == nbytes:
                self.stream = BlockStream(self.engine, FilterState.from_dict(saved["filter"]))
                if saved.get("stream") is not None:
                    self.stream.restore(saved["stream"])
                else:  # saved before the update-rate limit: every row was one engine step
                    self.stream.m, self.stream.rows = 1, n
                self.inputs.restore(saved["inputs"])
                self.health.restore(saved["health"])
                self.t0_boot = saved["t0_boot"]
                self.rows = start = n
                if n > 0:
                    self.last_row = self._row_from_line(body[n - 1], header)
            else:
                self._on_event("resume", f"{self.state_path}: does not match the log; "
                                         "replaying the whole log")
        for line in body[start:]:
            row = self._row_from_line(line, header)
            upd = self._step(row)
            logged = dict(zip(header, line.rstrip("\n").split(","), strict=True))
            if not math.isclose(float(logged["heading_mag_deg"]),
                                math.degrees(upd.heading_mag_rad) % 360.0, abs_tol=1e-9):
                raise LiveLogError(f"{self.path}: row {upd.index} does not reproduce its "
                                   "logged heading (log written by other code or settings)")
        self.resumed_rows = len(body)
        self._on_event("resume", f"{self.path}: resumed after {len(body)} rows "
                                 f"({len(body) - start} replayed from the log)")

    def _read_state(self) -> dict[str, Any] | None:
        if not self.state_path.exists():
            return None
        try:
            d = json.loads(self.state_path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            self._on_event("resume", f"{self.state_path}: unreadable ({exc}); replaying the log")
            return None
        if d.get("format") != _STATE_FORMAT:
            return None
        return dict(d)

    @staticmethod
    def _row_from_line(line: str, header: list[str]) -> InputRow:
        vals = dict(zip(header, line.rstrip("\n").split(","), strict=True))
        n = [float(vals[c]) for c in INPUT_COLUMNS[:-1]]
        return InputRow(n[0], n[1], n[2], n[3], n[4], n[5], n[6], n[7], n[8], n[9], n[10],
                        vals["time_utc"])

    # ------------------------------------------------------------------ stepping
    def _step(self, row: InputRow) -> LiveUpdate:
        sample, prior = self.inputs.sample(row)
        if self.stream is None:
            self.stream = BlockStream(self.engine, self.engine.initial_state(
                self.inputs.first_inputs(sample, prior)))
            self.t0_boot = row.time_boot_s
        assert self.t0_boot is not None and self.state is not None
        # FilterConfig.max_update_rate_hz: the stream runs the engine on block means and
        # propagates the last block's estimate to this row (as estimate does)
        info, warm = self.stream.advance(sample)
        t_s = row.time_boot_s - self.t0_boot
        health = self.health.update(t_s, info, self.state, warm)
        x, s = info.x, info.sigma
        dec = prior[0]
        psi = float(x[HEADING])
        upd = LiveUpdate(self.rows, row, t_s, x, s, dec, psi % (2 * math.pi),
                         (psi + dec) % (2 * math.pi), float(s[HEADING]), info, health, warm,
                         self.layout)
        self.rows += 1
        self.last_row = row
        return upd

    def _line(self, u: LiveUpdate) -> str:
        r, x, s = u.row, u.x, u.sigma
        psi = x[HEADING]
        vals: list[Any] = [getattr(r, c) for c in INPUT_COLUMNS]
        vals += [u.time_s, float(np.mod(np.degrees(psi), 360.0)), math.degrees(s[HEADING]),
                 float(np.mod(np.degrees(psi + u.declination_rad), 360.0)),
                 math.degrees(u.declination_rad), math.degrees(x[INCLINATION]),
                 math.degrees(s[INCLINATION]), x[FIELD], s[FIELD]]
        coef = np.concatenate([x[INDUCED], x[PERMANENT]])
        coef_s = np.concatenate([s[INDUCED], s[PERMANENT]])
        vals += list(coef) + list(coef_s)
        vals += [u.info.nis, bool(u.info.gated), bool(u.warmup)]
        for _, j, deg in optional_state_columns(self.layout):
            vals += [math.degrees(x[j]), math.degrees(s[j])] if deg else [x[j], s[j]]
        vals += [u.health.ok, u.health.reason.replace(",", ";"), u.health.nis_window,
                 u.health.gated_share]
        return ",".join(_fmt(v) for v in vals) + "\n"

    def process(self, row: InputRow) -> LiveUpdate:
        """One row through the engine; appends it to the log (flushed) and checkpoints when
        due."""
        upd = self._step(row)
        self._fh.write(self._line(upd))
        self._fh.flush()
        if upd.time_s - self._last_ckpt_t >= self.settings.checkpoint_s:
            self.checkpoint()
            self._last_ckpt_t = upd.time_s
        return upd

    @property
    def state(self) -> FilterState | None:
        """The engine state (after the last complete update block), None before the first row."""
        return None if self.stream is None else self.stream.state

    def checkpoint(self) -> None:
        """Save the state covering every row written so far (atomic)."""
        if self.state is None or self.stream is None:
            return
        self._fh.flush()
        os.fsync(self._fh.fileno())
        d = {"format": _STATE_FORMAT, "rows": self.rows, "bytes": self._fh.tell(),
             "t0_boot": self.t0_boot, "filter": self.state.to_dict(),
             "stream": self.stream.to_dict(),
             "inputs": self.inputs.to_dict(), "health": self.health.to_dict()}
        _atomic_write(self.state_path, json.dumps(d))

    def previous_row(self) -> dict[str, float] | None:
        """Time and attitude yaw of the last row (for the source's first rate after a resume)."""
        if self.last_row is None:
            return None
        return {"time_boot_s": self.last_row.time_boot_s,
                "ins_yaw_deg": self.last_row.ins_yaw_deg}

    @property
    def meta(self) -> dict[str, Any]:
        return dict(self._meta)

    def close(self) -> None:
        """Final checkpoint and close the log."""
        if not self._fh.closed:
            self.checkpoint()
            self._fh.close()

    def __enter__(self) -> LiveEstimator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
