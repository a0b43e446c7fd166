"""Manoeuvre advisor: which candidate flight plan to fly first, and for how long.

For every candidate plan the advisor simulates the *truth* path only (trajectory, main field at
the chosen site and date, a carrier field equal to the prior mean; no sensor noise — the bound
needs nothing else), then computes along it

* the posterior Cramér–Rao bound (:func:`magheading.analysis.bounds.pcrb`) of the magnetic
  heading and of the twelve carrier coefficients ``a … k, P, Q, R`` over time, and
* after each segment, the observability of the flight so far
  (:func:`magheading.analysis.bounds.observability`), whose weak directions name the
  combinations the flight has not yet separated.

A coefficient counts as *still unobservable* when its bound is at least
``unobservable_ratio`` (0.5) times its prior σ.  The matching observability threshold is the
prior-normalized information eigenvalue ``λ`` with ``1/√(1+λ) = unobservable_ratio``, i.e.
``λ = 1/ratio² − 1`` (3 for 0.5).

The answer ("what to fly first, and for how long") is the candidate whose heading bound first
falls below ``target_deg``, flown until that time; if no candidate reaches the target, the one
with the lowest bound, flown until its bound stops improving (within ``plateau_tolerance`` of its
best value).

Candidate plans
---------------
Bundled names (:func:`list_plans`) or TOML files with a ``[plan]`` table and
``[[plan.segments]]`` exactly as in a scenario (see :mod:`magheading.scenario`), plus an optional
``[candidate]`` table with ``name`` and ``description``.  The position keys of ``[plan]``
(``start_lat_deg``, ``start_lon_deg``, ``start_alt_m``) are optional here: the site given to
:func:`advise` overrides them.  Any other key is rejected with an error naming it.
"""

from __future__ import annotations

import datetime as _dt
import enum
import math
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from ..estimation.ekf import FilterConfig
from ..estimation.layout import CORE_LABELS, N_CORE

__all__ = [
    "AdvisorError",
    "StopReason",
    "Site",
    "AdvisorConfig",
    "CandidatePlan",
    "SegmentReport",
    "CandidateReport",
    "Recommendation",
    "Advice",
    "list_plans",
    "load_plan",
    "evaluate_plan",
    "advise",
]

#: Labels of the carrier coefficients reported by the advisor (positions 3…14 of the state).
COEFFICIENT_LABELS: tuple[str, ...] = CORE_LABELS[3:N_CORE]
_COEFF = slice(3, N_CORE)
_PLAN_KEYS: frozenset[str] = frozenset({
    "start_lat_deg", "start_lon_deg", "start_alt_m", "start_heading_true_deg", "speed_mps",
    "roll_rate_dps", "pitch_rate_dps", "segments",
})
_CANDIDATE_KEYS: frozenset[str] = frozenset({"name", "description"})

ProgressCallback = Callable[[int, int], None]


class AdvisorError(ValueError):
    """An invalid candidate plan or advisor setting (the message names the file and key)."""


class StopReason(enum.StrEnum):
    """Why the recommended flying time ends."""

    TARGET = "target"  # the heading bound fell below the target
    PLATEAU = "plateau"  # the target is out of reach; the bound stopped improving


@dataclass(frozen=True)
class Site:
    """Where and when the candidates would be flown.

    Parameters
    ----------
    lat_deg, lon_deg : float, optional
        Start position, deg.  ``None``: the plan file's value, else the default (55.75 N,
        37.62 E).
    alt_m : float, optional
        Start height above the WGS84 ellipsoid, m (plan file's value, else 1500 m).
    start_utc : datetime, optional
        Take-off time (UTC; naive means UTC).  Default 2026-05-15 07:30 UTC.
    field_model : str
        ``auto`` | ``wmm2025`` | ``wmmhr2025`` | ``igrf14``.
    """

    lat_deg: float | None = None
    lon_deg: float | None = None
    alt_m: float | None = None
    start_utc: _dt.datetime | None = None
    field_model: str = "auto"


_DEFAULT_POSITION = {"start_lat_deg": 55.75, "start_lon_deg": 37.62, "start_alt_m": 1500.0}
_DEFAULT_START = _dt.datetime(2026, 5, 15, 7, 30, tzinfo=_dt.UTC)


@dataclass(frozen=True)
class AdvisorConfig:
    """Settings of the advisor.

    Parameters
    ----------
    target_deg : float
        Heading-bound target, deg (1σ).
    rate_hz : float
        Measurement rate of the simulated flights, Hz (the bound depends on it).
    unobservable_ratio : float
        A coefficient is still unobservable while its bound is ≥ this fraction of its prior σ.
    plateau_tolerance : float
        "Stopped improving": the bound is within this relative margin of its best value.
    filter_config : FilterConfig
        Carrier-field prior (``induced_prior``, ``permanent_prior_nT`` as the mean — also used
        as the true carrier field of the simulation — and the prior σ), random walks and noise
        levels of the filter the bound is computed for.
    """

    target_deg: float = 0.1
    rate_hz: float = 10.0
    unobservable_ratio: float = 0.5
    plateau_tolerance: float = 0.05
    filter_config: FilterConfig = field(default_factory=FilterConfig)

    def __post_init__(self) -> None:
        if not (self.target_deg > 0 and math.isfinite(self.target_deg)):
            raise AdvisorError(f"target_deg must be > 0, got {self.target_deg}")
        if not (0 < self.rate_hz <= 200):
            raise AdvisorError(f"rate_hz must be in (0, 200], got {self.rate_hz}")
        if not 0 < self.unobservable_ratio < 1:
            raise AdvisorError(
                f"unobservable_ratio must be in (0, 1), got {self.unobservable_ratio}")
        if not self.plateau_tolerance >= 0:
            raise AdvisorError(f"plateau_tolerance must be >= 0, got {self.plateau_tolerance}")

    @property
    def weak_threshold(self) -> float:
        """Information eigenvalue matching ``unobservable_ratio`` (``1/ratio² − 1``)."""
        return 1.0 / self.unobservable_ratio**2 - 1.0


@dataclass(frozen=True)
class CandidatePlan:
    """A validated candidate plan.

    Attributes
    ----------
    name : str
        Short name (the bundled name, the ``[candidate] name`` or the file stem).
    description : str
    plan : dict
        The ``[plan]`` table (segments included), as parsed.
    source : str
        Where it came from (``bundled:<name>`` or the file path).
    """

    name: str
    description: str
    plan: Mapping[str, Any]
    source: str


@dataclass(frozen=True)
class SegmentReport:
    """State of knowledge at the end of one segment of a candidate.

    Attributes
    ----------
    index : int
        Segment number in the plan.
    kind : str
        Segment type (``straight``, ``orbit360`` …).
    end_time_s : float
        Time of the segment's last sample, s from take-off.
    heading_sigma_deg : float
        PCRB of the magnetic heading there, deg.
    coefficient_ratio : dict
        PCRB / prior σ for each coefficient ``a … R``.
    unobservable : tuple of str
        Coefficients whose ratio is still ≥ ``unobservable_ratio``.
    weak_directions : tuple of str
        Names of the weak information directions of the flight so far (distinct, weakest first).
    """

    index: int
    kind: str
    end_time_s: float
    heading_sigma_deg: float
    coefficient_ratio: dict[str, float]
    unobservable: tuple[str, ...]
    weak_directions: tuple[str, ...]


@dataclass(frozen=True)
class CandidateReport:
    """The bound over time for one candidate.

    Attributes
    ----------
    name, description, source : str
    time_s : ndarray (N,)
    heading_sigma_deg : ndarray (N,)
        PCRB of the magnetic heading, deg.
    coefficient_sigma : ndarray (N, 12)
        PCRB of ``a … k`` (1) and ``P, Q, R`` (nT).
    coefficient_prior_sigma : ndarray (12,)
    segments : tuple of SegmentReport
    target_time_s : float or None
        First time the heading bound is ≤ the target (None: never).
    plateau_time_s : float
        First time the bound is within ``plateau_tolerance`` of its best value.
    best_heading_sigma_deg : float
        Lowest heading bound over the plan.
    """

    name: str
    description: str
    source: str
    time_s: np.ndarray
    heading_sigma_deg: np.ndarray
    coefficient_sigma: np.ndarray
    coefficient_prior_sigma: np.ndarray
    segments: tuple[SegmentReport, ...]
    target_time_s: float | None
    plateau_time_s: float
    best_heading_sigma_deg: float

    @property
    def duration_s(self) -> float:
        return float(self.time_s[-1])

    def heading_sigma_at(self, time_s: float) -> float:
        """Heading bound at the last sample not after ``time_s``, deg."""
        k = int(np.searchsorted(self.time_s, time_s + 1e-9, side="right")) - 1
        return float(self.heading_sigma_deg[max(k, 0)])


@dataclass(frozen=True)
class Recommendation:
    """What to fly first and for how long.

    Attributes
    ----------
    candidate : str
        Name of the recommended plan.
    fly_s : float
        Flying time after which the heading bound is at the target (or stops improving), s.
    stop : StopReason
    heading_sigma_deg : float
        Heading bound at ``fly_s``, deg.
    segment_index : int
        Segment of the plan in which ``fly_s`` falls.
    """

    candidate: str
    fly_s: float
    stop: StopReason
    heading_sigma_deg: float
    segment_index: int

    def sentence(self, target_deg: float) -> str:
        """One-line answer in words."""
        if self.stop is StopReason.TARGET:
            return (f"fly '{self.candidate}' first: the heading bound falls below "
                    f"{target_deg:g}° after {self.fly_s:.0f} s (during segment {self.segment_index}).")
        return (f"no candidate reaches {target_deg:g}°; fly '{self.candidate}' for "
                f"{self.fly_s:.0f} s (through segment {self.segment_index}): after that its "
                f"heading bound "
                f"stops improving at {self.heading_sigma_deg:.3g}°.")


@dataclass(frozen=True)
class Advice:
    """Result of :func:`advise`."""

    candidates: tuple[CandidateReport, ...]
    recommendation: Recommendation
    config: AdvisorConfig
    site: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        """JSON-able summary (per segment; no full time series)."""
        cands = []
        for c in self.candidates:
            cands.append({
                "name": c.name,
                "description": c.description,
                "source": c.source,
                "duration_s": c.duration_s,
                "best_heading_sigma_deg": c.best_heading_sigma_deg,
                "target_time_s": c.target_time_s,
                "plateau_time_s": c.plateau_time_s,
                "segments": [{
                    "index": s.index,
                    "type": s.kind,
                    "end_time_s": s.end_time_s,
                    "heading_sigma_deg": s.heading_sigma_deg,
                    "coefficient_pcrb_over_prior": s.coefficient_ratio,
                    "unobservable": list(s.unobservable),
                    "weak_directions": list(s.weak_directions),
                } for s in c.segments],
            })
        r = self.recommendation
        return {
            "target_deg": self.config.target_deg,
            "rate_hz": self.config.rate_hz,
            "unobservable_ratio": self.config.unobservable_ratio,
            "site": self.site,
            "candidates": cands,
            "recommendation": {
                "candidate": r.candidate,
                "fly_s": r.fly_s,
                "stop": r.stop.value,
                "heading_sigma_deg": r.heading_sigma_deg,
                "segment_index": r.segment_index,
                "text": r.sentence(self.config.target_deg),
            },
        }


# ----------------------------------------------------------------------------- candidate plans
def _bundled_dir() -> Any:
    return resources.files("magheading") / "plans"


def list_plans() -> list[tuple[str, str]]:
    """Bundled candidate plans as ``(name, description)`` pairs, sorted by name."""
    out = []
    for entry in _bundled_dir().iterdir():
        if entry.name.endswith(".toml"):
            data = tomllib.loads(entry.read_text(encoding="utf-8"))
            out.append((entry.name[:-5], str(data.get("candidate", {}).get("description", ""))))
    return sorted(out)


def _check_document(data: Mapping[str, Any], label: str) -> tuple[str | None, str, dict]:
    unknown = sorted(set(data) - {"plan", "candidate"})
    if unknown:
        raise AdvisorError(f"{label}: unknown key '{unknown[0]}' (a candidate plan file has "
                           f"only [candidate] and [plan] with [[plan.segments]])")
    if "plan" not in data or not isinstance(data["plan"], Mapping):
        raise AdvisorError(f"{label}: missing table 'plan'")
    cand = data.get("candidate", {})
    if not isinstance(cand, Mapping):
        raise AdvisorError(f"{label}: key 'candidate' must be a table")
    bad = sorted(set(cand) - _CANDIDATE_KEYS)
    if bad:
        raise AdvisorError(f"{label}: unknown key 'candidate.{bad[0]}' (allowed: name, "
                           f"description)")
    plan = dict(data["plan"])
    bad = sorted(set(plan) - _PLAN_KEYS)
    if bad:
        raise AdvisorError(f"{label}: unknown key 'plan.{bad[0]}' (allowed: "
                           f"{', '.join(sorted(_PLAN_KEYS))})")
    if "segments" not in plan:
        raise AdvisorError(f"{label}: missing key 'plan.segments'")
    name = cand.get("name")
    return (None if name is None else str(name)), str(cand.get("description", "")), plan


def _scenario_document(plan: Mapping[str, Any], site: Site, config: AdvisorConfig,
                       name: str) -> dict[str, Any]:
    p = dict(plan)
    for key, value in (("start_lat_deg", site.lat_deg), ("start_lon_deg", site.lon_deg),
                       ("start_alt_m", site.alt_m)):
        if value is not None:
            p[key] = float(value)
        else:
            p.setdefault(key, _DEFAULT_POSITION[key])
    cfg = config.filter_config
    start = site.start_utc or _DEFAULT_START
    return {
        "scenario": {"name": name, "seed": 0, "rate_hz": float(config.rate_hz),
                     "start_utc": start, "field_model": site.field_model},
        "plan": p,
        "carrier": {"A": np.asarray(cfg.induced_prior, float).reshape(3, 3).tolist(),
                    "p_nT": [float(v) for v in cfg.permanent_prior_nT]},
        "fluxgate": {"white_sigma_nT": 0.0},
        "ins": {"attitude_noise_deg": 0.0},
    }


def _validate(candidate: CandidatePlan) -> None:
    from magheading.scenario import ScenarioError, scenario_from_dict

    doc = _scenario_document(candidate.plan, Site(), AdvisorConfig(), candidate.name)
    try:
        scenario_from_dict(doc, source=candidate.source)
    except ScenarioError as exc:
        raise AdvisorError(str(exc)) from None


def load_plan(name_or_path: str | Path) -> CandidatePlan:
    """Load a bundled candidate by name (:func:`list_plans`) or a plan TOML file by path.

    Raises
    ------
    AdvisorError
        Unknown name, unreadable TOML, or invalid content (the file and the key are named).
    """
    p = Path(name_or_path)
    if p.suffix.lower() == ".toml" or p.exists():
        if not p.is_file():
            raise AdvisorError(f"{p}: no such plan file")
        text = p.read_text(encoding="utf-8")
        label, default_name = str(p), p.stem
    else:
        entry = _bundled_dir() / f"{name_or_path}.toml"
        if not entry.is_file():
            names = ", ".join(n for n, _ in list_plans())
            raise AdvisorError(f"unknown plan {str(name_or_path)!r} (bundled: {names}; or give "
                               f"a .toml path)")
        text = entry.read_text(encoding="utf-8")
        label, default_name = f"bundled:{name_or_path}", str(name_or_path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise AdvisorError(f"{label}: not valid TOML: {exc}") from None
    return plan_from_dict(data, source=label, default_name=default_name)


def plan_from_dict(data: Mapping[str, Any], source: str = "plan",
                   default_name: str = "plan") -> CandidatePlan:
    """Validate a candidate given as a parsed TOML document (see the module docstring)."""
    name, description, plan = _check_document(data, source)
    cand = CandidatePlan(name or default_name, description, plan, source)
    _validate(cand)
    return cand


# ----------------------------------------------------------------------------- evaluation
def _first_time(time_s: np.ndarray, mask: np.ndarray) -> float | None:
    idx = np.flatnonzero(mask)
    return None if idx.size == 0 else float(time_s[idx[0]])


def evaluate_plan(candidate: CandidatePlan, site: Site | None = None,
                  config: AdvisorConfig | None = None) -> CandidateReport:
    """Heading and coefficient bounds over time, and observability after each segment.

    Parameters
    ----------
    candidate : CandidatePlan
    site : Site, optional
    config : AdvisorConfig, optional

    Returns
    -------
    CandidateReport
    """
    from magheading.estimation.ekf import initial_state
    from magheading.estimation.inputs import prepare_inputs
    from magheading.scenario import ScenarioError, scenario_from_dict, simulate_with_truth

    from .bounds import observability, pcrb, truth_states

    site = site or Site()
    cfg = config or AdvisorConfig()
    fcfg = cfg.filter_config
    try:
        scn = scenario_from_dict(_scenario_document(candidate.plan, site, cfg, candidate.name),
                                 source=candidate.source)
    except ScenarioError as exc:
        raise AdvisorError(str(exc)) from None
    record, truth = simulate_with_truth(scn)
    inputs = prepare_inputs(record)
    bound = pcrb(record, inputs, fcfg)
    _, P0 = initial_state(inputs, fcfg)
    prior_sigma = np.sqrt(np.diag(P0))[:N_CORE]
    t = record.time_s
    heading_deg = np.degrees(bound[:, 0])
    coeff = bound[:, _COEFF]
    coeff_prior = prior_sigma[_COEFF]

    states = truth_states(record)
    pitch = np.radians(record.column("true_pitch_deg"))
    roll = np.radians(record.column("true_roll_deg"))
    seg_idx = np.asarray(truth.trajectory.segment_index)
    kinds = [type(s).__name__ for s in scn.plan.segments]
    type_names = {v: k for k, v in _segment_types().items()}
    reports = []
    for i in range(len(scn.plan.segments)):
        rows = np.flatnonzero(seg_idx == i)
        if rows.size == 0:
            continue
        end = int(rows[-1])
        obs = observability(states[:end + 1], pitch[:end + 1], roll[:end + 1],
                            inputs.rates_rad_s[:end + 1], prior_sigma, fcfg,
                            threshold=cfg.weak_threshold)
        names: list[str] = []
        for _, desc, _ in obs.weak:
            if desc not in names:
                names.append(desc)
        ratio = coeff[end] / coeff_prior
        reports.append(SegmentReport(
            index=i,
            kind=type_names.get(kinds[i], kinds[i]),
            end_time_s=float(t[end]),
            heading_sigma_deg=float(heading_deg[end]),
            coefficient_ratio={lbl: float(r) for lbl, r in zip(COEFFICIENT_LABELS, ratio,
                                                                strict=True)},
            unobservable=tuple(lbl for lbl, r in zip(COEFFICIENT_LABELS, ratio, strict=True)
                               if r >= cfg.unobservable_ratio),
            weak_directions=tuple(names),
        ))
    best = float(np.min(heading_deg))
    target_time = _first_time(t, heading_deg <= cfg.target_deg)
    plateau = _first_time(t, heading_deg <= best * (1.0 + cfg.plateau_tolerance))
    return CandidateReport(
        name=candidate.name,
        description=candidate.description,
        source=candidate.source,
        time_s=t,
        heading_sigma_deg=heading_deg,
        coefficient_sigma=coeff,
        coefficient_prior_sigma=coeff_prior,
        segments=tuple(reports),
        target_time_s=target_time,
        plateau_time_s=float(plateau if plateau is not None else t[-1]),
        best_heading_sigma_deg=best,
    )


def _segment_types() -> dict[str, str]:
    from magheading.trajectory import SEGMENT_TYPES

    return {name: cls.__name__ for name, cls in SEGMENT_TYPES.items()}


def _segment_at(report: CandidateReport, time_s: float) -> int:
    for s in report.segments:
        if time_s <= s.end_time_s + 1e-9:
            return s.index
    return report.segments[-1].index


def recommend(reports: Sequence[CandidateReport]) -> Recommendation:
    """Pick the candidate to fly first (see the module docstring)."""
    if not reports:
        raise AdvisorError("no candidate plan given")
    reached = [r for r in reports if r.target_time_s is not None]
    if reached:
        best = min(reached, key=lambda r: (r.target_time_s, r.best_heading_sigma_deg))
        fly, stop = float(best.target_time_s), StopReason.TARGET  # type: ignore[arg-type]
    else:
        best = min(reports, key=lambda r: (r.best_heading_sigma_deg, r.plateau_time_s))
        fly, stop = best.plateau_time_s, StopReason.PLATEAU
    # the segment that brought the bound there: the one holding the sample just before
    k = int(np.searchsorted(best.time_s, fly - 1e-9, side="left"))
    before = float(best.time_s[max(k - 1, 0)])
    return Recommendation(best.name, fly, stop, best.heading_sigma_at(fly),
                          _segment_at(best, before))


def advise(
    plans: Sequence[str | Path | CandidatePlan],
    site: Site | None = None,
    config: AdvisorConfig | None = None,
    progress: ProgressCallback | None = None,
) -> Advice:
    """Evaluate candidate plans side by side and recommend what to fly first.

    Parameters
    ----------
    plans : sequence of str, Path or CandidatePlan
        Bundled names, plan TOML paths or loaded candidates (at least one).
    site : Site, optional
    config : AdvisorConfig, optional
    progress : callable(done, total), optional
        Called after each evaluated candidate.

    Returns
    -------
    Advice
    """
    if len(plans) == 0:
        raise AdvisorError("no candidate plan given")
    site = site or Site()
    cfg = config or AdvisorConfig()
    cands = [p if isinstance(p, CandidatePlan) else load_plan(p) for p in plans]
    names = [c.name for c in cands]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise AdvisorError(f"candidate name {dup[0]!r} given more than once")
    reports = []
    for i, c in enumerate(cands):
        reports.append(evaluate_plan(c, site, cfg))
        if progress is not None:
            progress(i + 1, len(cands))
    start = site.start_utc or _DEFAULT_START
    site_d = {"lat_deg": site.lat_deg, "lon_deg": site.lon_deg, "alt_m": site.alt_m,
              "start_utc": start.isoformat(), "field_model": site.field_model}
    return Advice(tuple(reports), recommend(reports), cfg, site_d)
