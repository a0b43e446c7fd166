"""Simulation scenarios: a TOML schema and :func:`simulate`, which composes the models.

A scenario file has these sections (keys not listed are errors that name the key and the file;
angles are in degrees, as everywhere at the I/O boundary):

``[scenario]``
    ``name`` (str, required), ``description`` (str, ``""``), ``seed`` (int, ``0``), ``rate_hz``
    (float, ``10``), ``start_utc`` (ISO 8601 date-time or a TOML date-time; naive means UTC;
    required), ``field_model`` (``"auto"`` | ``"wmm2025"`` | ``"wmmhr2025"`` | ``"igrf14"``,
    case-insensitive, ``"auto"``).
``[plan]``
    ``start_lat_deg``, ``start_lon_deg`` (required), ``start_alt_m`` (m above the WGS84
    ellipsoid, ``1000``), ``start_heading_true_deg`` (TRUE heading, ``0``), ``speed_mps``
    (``60``), ``roll_rate_dps`` (``10``), ``pitch_rate_dps`` (``2``) and a non-empty list
    ``[[plan.segments]]`` of tables ``{type = ..., parameters...}`` handed to
    :func:`magheading.trajectory.segment_from_dict` (types ``straight``, ``turn``, ``orbit360``,
    ``s_turns``, ``compensation_box``, ``climb``, ``pitch``, ``roll``, ``yaw``).
``[anomaly]``
    ``kind = "none"`` (default, no crustal field), ``"synthetic"`` or ``"file"``.  Synthetic:
    ``rms_nT`` (100), ``correlation_length_m`` (5000), ``spectral_slope`` (4), ``spacing_m``
    (250), ``size_m`` (square extent; default: the track's extent plus four correlation
    lengths on every side), ``survey_alt_m`` (altitude of the synthesised surface; default
    300 m below the lowest point of the flight, at least 0), ``dipoles`` (0).  File: ``path``
    (relative to the TOML file).  Both: ``outside = "raise" | "zero"`` (``"raise"``).  The map
    is given vector components from the main-field direction at its origin and continued
    upward to the flight altitude.
``[temporal]``
    Absent: no temporal variation.  Present: the keyword arguments of
    :class:`magheading.field.temporal.TemporalVariationConfig` (``diurnal``, ``f107_sfu``,
    ``disturbance_sigma_nT``, ``disturbance_tau_s``, ``storm_amplitude_nT``, ``storm_onset_s``,
    ``storm_recovery_s``; the class's defaults apply).
``[carrier]``
    Either ``A`` (3×3 list, dimensionless) and ``p_nT`` (3 list, nT) — each defaults to zeros —
    or ``random = {induced_sigma = 0.03, permanent_sigma_nT = 2000}`` (drawn from the scenario
    seed).  ``[[carrier.events]]``: ``time_s`` and ``delta_A`` / ``delta_p_nT`` (zeros) or
    ``random = {induced_sigma, permanent_sigma_nT}``.  Absent by default (every scenario
    decides what its carrier carries):

    * ``[carrier.eddy]``: Tolles–Lawson eddy currents ``E · dH/dt`` with ``coefficients_s``
      (3×3, s) and ``sigma_s`` (0: each run adds N(0, sigma_s²) to every coefficient);
    * ``[[carrier.interference]]``: switched loads (steps at ``on_s`` and ``off_s``),
      ``field_nT`` (3 list, zeros), ``field_sigma_nT`` (0: per-run spread of each component),
      ``noise_sigma_nT`` (0: extra white noise while on);
    * ``[[carrier.currents]]``: currents following the manoeuvres (servos, actuators),
      ``signal`` (``abs_roll_rate`` deg/s | ``abs_pitch_rate`` deg/s | ``bank`` deg |
      ``load_factor``, required), ``gain_nT`` (3 list: nT per unit, zeros), ``gain_sigma_nT``
      (0: per-run spread), ``tau_s`` (0.5: lag of the current behind the signal).
``[fluxgate]``
    ``preset`` (``"aircraft"`` by default, or ``"ideal"``; :data:`magheading.sensors.FLUXGATE_PRESETS`)
    and any keyword argument of :class:`magheading.sensors.FluxgateModel`, which overrides the
    preset's value; any ``*_rad`` parameter is given in degrees as ``*_deg``.  The
    ``aircraft`` preset is realistic: 40 ± 10 ms magnetometer delay against the attitude with
    4 ms jitter, 0.1 ± 0.02 s sensor time constant, temperature drift of bias and scale
    (10 K warm-up over 15 min, −2 K/km), 3 nT of 1/f noise, 10 nT white, 2 nT quantization.
    ``ideal`` is 10 nT of white noise and nothing else.
``[ins]``
    ``preset`` (``"tactical"`` by default, ``"navigation-grade"``, ``"mems"`` or ``"ideal"``;
    :data:`magheading.sensors.INS_PRESETS`, datasheet classes cited there) and any keyword
    argument of :class:`magheading.sensors.AttitudeReferenceModel`, likewise overriding the
    preset, ``*_deg`` for ``*_rad``.  ``ideal`` is 0.05° of white attitude noise and a perfect
    heading rate (the ``textbook`` scenario).

Every realistic term the simulator used is written into the record's metadata under
``"generator"`` (drawn values included), so a file documents what it contains and the bound
(:func:`magheading.analysis.bounds.pcrb`) can use exactly the generator's noise model.

Random streams
--------------
One scenario seed feeds ``numpy.random.SeedSequence(seed).spawn(len(STREAMS))``; the streams
are assigned once and for all (:data:`STREAMS`, append only), so adding a noise source to one
part never reshuffles the others: trajectory (truth variation of campaigns), anomaly map,
temporal variation, carrier coefficients (then the carrier's per-run spreads), carrier
interference noise, fluxgate (white, Gauss–Markov), INS (white, attitude Gauss–Markov), spare,
fluxgate timing (run-to-run delay and lag, jitter), fluxgate slow terms (1/f), INS slow terms
(heading-rate noise and bias, Schuler, turn-on biases).

Simulation
----------
See :func:`simulate`.
"""

from __future__ import annotations

import datetime as _dt
import inspect
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pandas as pd
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from magheading.carrier import (
    CarrierModel,
    ChangeEvent,
    CurrentSignal,
    EddyCurrentModel,
    InterferenceSource,
    ManoeuvreCurrent,
    PoissonCoefficients,
    random_coefficients,
)
from magheading.record import COEFF_NAMES, FlightRecord

__all__ = [
    "STREAMS",
    "ScenarioError",
    "Scenario",
    "SimulationTruth",
    "Simulator",
    "list_scenarios",
    "load_scenario",
    "scenario_from_dict",
    "simulate",
    "simulate_with_truth",
    "stream",
    "idealized",
    "TruthVariation",
    "vary_scenario",
    "generator_metadata",
]

#: Order of the random streams spawned from the scenario seed (never reorder; append only).
STREAMS: tuple[str, ...] = (
    "trajectory",
    "anomaly",
    "temporal",
    "carrier",
    "interference",
    "fluxgate",
    "ins",
    "spare",
    "fluxgate_timing",
    "fluxgate_slow",
    "ins_slow",
)

#: Preset used when a scenario's ``[ins]`` table names none (realistic by default).
DEFAULT_INS_PRESET = "tactical"
#: Preset used when a scenario's ``[fluxgate]`` table names none (realistic by default).
DEFAULT_FLUXGATE_PRESET = "aircraft"


class ScenarioError(ValueError):
    """An invalid scenario (the message names the file, the key and the problem)."""


# --------------------------------------------------------------------------------------------
# schema
# --------------------------------------------------------------------------------------------
class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def _matrix3(v: Any, name: str) -> list[list[float]]:
    arr = np.asarray(v, dtype=float)
    if arr.shape != (3, 3) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be a finite 3x3 list of lists")
    return arr.tolist()


def _vector3(v: Any, name: str) -> list[float]:
    arr = np.asarray(v, dtype=float)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be a list of 3 finite numbers")
    return arr.tolist()


class ScenarioInfo(_Section):
    name: str = Field(min_length=1)
    description: str = ""
    seed: int = 0
    rate_hz: float = Field(10.0, gt=0.0, le=2000.0)
    start_utc: _dt.datetime
    field_model: str = "auto"

    @field_validator("start_utc")
    @classmethod
    def _utc(cls, v: _dt.datetime) -> _dt.datetime:
        if v.tzinfo is None:
            return v.replace(tzinfo=_dt.UTC)
        return v.astimezone(_dt.UTC)

    @field_validator("field_model")
    @classmethod
    def _model(cls, v: str) -> str:
        from magheading.field.main import FieldModel

        allowed = [m.value for m in FieldModel]
        if v.lower() not in allowed:
            raise ValueError(f"unknown field model {v!r} (use one of {', '.join(allowed)})")
        return v.lower()


class PlanSection(_Section):
    start_lat_deg: float = Field(ge=-89.0, le=89.0)
    start_lon_deg: float
    start_alt_m: float = 1000.0
    start_heading_true_deg: float = 0.0
    speed_mps: float = Field(60.0, gt=0.0)
    roll_rate_dps: float = Field(10.0, gt=0.0)
    pitch_rate_dps: float = Field(2.0, gt=0.0)
    segments: list[dict[str, Any]] = Field(min_length=1)


class NoAnomaly(_Section):
    kind: Literal["none"] = "none"


class SyntheticAnomaly(_Section):
    kind: Literal["synthetic"]
    rms_nT: float = Field(100.0, ge=0.0)
    correlation_length_m: float = Field(5000.0, gt=0.0)
    spectral_slope: float = Field(4.0, gt=2.0)
    spacing_m: float = Field(250.0, gt=0.0)
    size_m: float | None = Field(None, gt=0.0)
    survey_alt_m: float | None = None
    dipoles: int = Field(0, ge=0)
    outside: Literal["raise", "zero"] = "raise"


class FileAnomaly(_Section):
    kind: Literal["file"]
    path: str
    outside: Literal["raise", "zero"] = "raise"


class RandomCoefficients(_Section):
    induced_sigma: float = Field(0.03, ge=0.0)
    permanent_sigma_nT: float = Field(2000.0, ge=0.0)


class EventSection(_Section):
    time_s: float
    delta_A: list[list[float]] | None = None
    delta_p_nT: list[float] | None = None
    random: RandomCoefficients | None = None

    @field_validator("delta_A")
    @classmethod
    def _a(cls, v: Any) -> Any:
        return None if v is None else _matrix3(v, "delta_A")

    @field_validator("delta_p_nT")
    @classmethod
    def _p(cls, v: Any) -> Any:
        return None if v is None else _vector3(v, "delta_p_nT")


class EddySection(_Section):
    coefficients_s: list[list[float]] = Field(
        default_factory=lambda: [[0.0] * 3 for _ in range(3)])
    sigma_s: float = Field(0.0, ge=0.0)

    @field_validator("coefficients_s")
    @classmethod
    def _e(cls, v: Any) -> Any:
        return _matrix3(v, "coefficients_s")


class InterferenceSection(_Section):
    on_s: float
    off_s: float
    field_nT: list[float] = Field(default_factory=lambda: [0.0, 0.0, 0.0])
    field_sigma_nT: float = Field(0.0, ge=0.0)
    noise_sigma_nT: float = Field(0.0, ge=0.0)

    @field_validator("field_nT")
    @classmethod
    def _f(cls, v: Any) -> Any:
        return _vector3(v, "field_nT")


class CurrentSection(_Section):
    signal: Literal["abs_roll_rate", "abs_pitch_rate", "bank", "load_factor"]
    gain_nT: list[float] = Field(default_factory=lambda: [0.0, 0.0, 0.0])
    gain_sigma_nT: float = Field(0.0, ge=0.0)
    tau_s: float = Field(0.5, ge=0.0)

    @field_validator("gain_nT")
    @classmethod
    def _g(cls, v: Any) -> Any:
        return _vector3(v, "gain_nT")


class CarrierSection(_Section):
    A: list[list[float]] | None = None
    p_nT: list[float] | None = None
    random: RandomCoefficients | None = None
    events: list[EventSection] = Field(default_factory=list)
    eddy: EddySection | None = None
    interference: list[InterferenceSection] = Field(default_factory=list)
    currents: list[CurrentSection] = Field(default_factory=list)

    @field_validator("A")
    @classmethod
    def _a(cls, v: Any) -> Any:
        return None if v is None else _matrix3(v, "A")

    @field_validator("p_nT")
    @classmethod
    def _p(cls, v: Any) -> Any:
        return None if v is None else _vector3(v, "p_nT")


class ScenarioFile(_Section):
    """The whole TOML document (see the module docstring)."""

    scenario: ScenarioInfo
    plan: PlanSection
    anomaly: NoAnomaly | SyntheticAnomaly | FileAnomaly = Field(
        default_factory=NoAnomaly, discriminator="kind"
    )
    temporal: dict[str, Any] | None = None
    carrier: CarrierSection = Field(default_factory=CarrierSection)
    fluxgate: dict[str, Any] = Field(default_factory=dict)
    ins: dict[str, Any] = Field(default_factory=dict)


# --------------------------------------------------------------------------------------------
# the validated scenario
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Scenario:
    """A validated scenario: the parsed document plus the library objects built from it.

    Attributes
    ----------
    spec : ScenarioFile
        The validated TOML content.
    plan : magheading.trajectory.FlightPlan
        The flight plan.
    fluxgate : magheading.sensors.FluxgateModel
        Magnetometer error model.
    ins : magheading.sensors.AttitudeReferenceModel
        Attitude-reference (INS) error model.
    temporal : magheading.field.temporal.TemporalVariationConfig or None
        Temporal variation (None: none).
    source : pathlib.Path or None
        The TOML file, if any (relative map paths are resolved against its folder).
    """

    spec: ScenarioFile
    plan: Any
    fluxgate: Any
    ins: Any
    temporal: Any = None
    source: Path | None = None
    anomaly_path: Path | None = field(default=None)

    @property
    def name(self) -> str:
        return self.spec.scenario.name

    @property
    def description(self) -> str:
        return self.spec.scenario.description

    @property
    def seed(self) -> int:
        return self.spec.scenario.seed

    @property
    def rate_hz(self) -> float:
        return self.spec.scenario.rate_hz

    @property
    def start_utc(self) -> _dt.datetime:
        return self.spec.scenario.start_utc

    @property
    def field_model(self) -> str:
        return self.spec.scenario.field_model


def _label(source: str | Path | None) -> str:
    return str(source) if source is not None else "scenario"


def _format_validation(exc: ValidationError, label: str) -> str:
    parts = []
    for err in exc.errors():
        loc = ".".join(str(x) for x in err["loc"])
        if err["type"] == "extra_forbidden":
            parts.append(f"unknown key '{loc}'")
        elif err["type"] == "missing":
            parts.append(f"missing key '{loc}'")
        else:
            got = err.get("input")
            shown = "" if isinstance(got, dict | list) else f" (got {got!r})"
            parts.append(f"key '{loc}': {err['msg']}{shown}")
    return f"{label}: " + "; ".join(parts)


def _kwargs_for(cls: type, table: Mapping[str, Any], section: str, label: str) -> dict[str, Any]:
    """Map a TOML table onto ``cls``'s keyword arguments (``x_deg`` → ``x_rad``)."""
    params = {
        n: p
        for n, p in inspect.signature(cls).parameters.items()
        if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)
    }
    out: dict[str, Any] = {}
    for key, value in table.items():
        if key in params:
            out[key] = value
            continue
        if key.endswith("_deg") and key[:-4] + "_rad" in params:
            out[key[:-4] + "_rad"] = np.radians(np.asarray(value, dtype=float)).tolist()
            continue
        allowed = sorted({n[:-4] + "_deg" if n.endswith("_rad") else n for n in params})
        raise ScenarioError(
            f"{label}: unknown key '{section}.{key}' (allowed: {', '.join(allowed)})"
        )
    return out


def _build(cls: type, table: Mapping[str, Any], section: str, label: str,
           presets: Mapping[str, Mapping[str, Any]] | None = None,
           default_preset: str | None = None) -> Any:
    base: dict[str, Any] = {}
    if presets is not None:
        table = dict(table)
        preset = table.pop("preset", default_preset)
        if not isinstance(preset, str) or preset not in presets:
            raise ScenarioError(f"{label}: key '{section}.preset': unknown preset {preset!r} "
                                f"(choose one of {', '.join(presets)})")
        base = dict(presets[preset])
    kw = {**base, **_kwargs_for(cls, table, section, label)}
    try:
        return cls(**kw)
    except (ValueError, TypeError) as exc:
        raise ScenarioError(f"{label}: [{section}] {exc}") from exc


def scenario_from_dict(data: Mapping[str, Any], source: str | Path | None = None) -> Scenario:
    """Validate a scenario given as a dictionary (the parsed TOML).

    Parameters
    ----------
    data : mapping
        The document (see the module docstring).
    source : str or Path, optional
        The file it came from: used in error messages and to resolve relative map paths.

    Raises
    ------
    ScenarioError
        Naming the file, the key and the problem.
    """
    from magheading.sensors import (
        FLUXGATE_PRESETS,
        INS_PRESETS,
        AttitudeReferenceModel,
        FluxgateModel,
    )
    from magheading.trajectory import FlightPlan, TrajectoryError, segment_from_dict

    label = _label(source)
    try:
        spec = ScenarioFile.model_validate(dict(data))
    except ValidationError as exc:
        raise ScenarioError(_format_validation(exc, label)) from None
    segs = []
    for i, seg in enumerate(spec.plan.segments):
        try:
            segs.append(segment_from_dict(seg))
        except TrajectoryError as exc:
            raise ScenarioError(f"{label}: plan.segments[{i}]: {exc}") from None
    p = spec.plan
    try:
        plan = FlightPlan(
            tuple(segs),
            start_lat_deg=p.start_lat_deg,
            start_lon_deg=p.start_lon_deg,
            start_alt_m=p.start_alt_m,
            start_heading_deg=p.start_heading_true_deg,
            speed_mps=p.speed_mps,
            roll_rate_dps=p.roll_rate_dps,
            pitch_rate_dps=p.pitch_rate_dps,
        )
    except TrajectoryError as exc:
        raise ScenarioError(f"{label}: [plan] {exc}") from None
    fluxgate = _build(FluxgateModel, spec.fluxgate, "fluxgate", label, FLUXGATE_PRESETS,
                      DEFAULT_FLUXGATE_PRESET)
    ins = _build(AttitudeReferenceModel, spec.ins, "ins", label, INS_PRESETS, DEFAULT_INS_PRESET)
    temporal = None
    if spec.temporal is not None:
        from magheading.field.temporal import TemporalVariationConfig

        temporal = _build(TemporalVariationConfig, spec.temporal, "temporal", label)
    c = spec.carrier
    if c.random is not None and (c.A is not None or c.p_nT is not None):
        raise ScenarioError(
            f"{label}: [carrier] give either 'random' or explicit 'A'/'p_nT', not both"
        )
    for i, ev in enumerate(c.events):
        if ev.random is not None and (ev.delta_A is not None or ev.delta_p_nT is not None):
            raise ScenarioError(
                f"{label}: carrier.events[{i}]: give either 'random' or 'delta_A'/'delta_p_nT'"
            )
    for i, src in enumerate(c.interference):
        if src.off_s <= src.on_s:
            raise ScenarioError(
                f"{label}: carrier.interference[{i}]: off_s must be later than on_s"
            )
    anomaly_path = None
    if isinstance(spec.anomaly, FileAnomaly):
        ap = Path(spec.anomaly.path).expanduser()
        if not ap.is_absolute():
            base = Path(source).resolve().parent if source is not None else Path.cwd()
            ap = base / ap
        if not ap.exists():
            raise ScenarioError(f"{label}: key 'anomaly.path': file {ap} does not exist")
        anomaly_path = ap
    return Scenario(
        spec=spec,
        plan=plan,
        fluxgate=fluxgate,
        ins=ins,
        temporal=temporal,
        source=Path(source) if source is not None else None,
        anomaly_path=anomaly_path,
    )


def idealized(scenario: Scenario | str | Path) -> Scenario:
    """The textbook version of a scenario: the same flight, carrier and map with ideal sensors.

    ``[ins]`` and ``[fluxgate]`` get ``preset = "ideal"`` (their explicit keys are kept, so a
    scenario's own white-noise levels stay), and the carrier's eddy currents, switched loads and
    manoeuvre currents are removed.  ``idealized("seed-paper")`` flies like ``textbook``.  For
    tests of ideal-world properties (round trips, exact identities, code equivalences).
    """
    scn = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    data = scn.spec.model_dump(mode="python")
    data["ins"] = {**data.get("ins", {}), "preset": "ideal"}
    data["fluxgate"] = {**data.get("fluxgate", {}), "preset": "ideal"}
    car = data["carrier"]
    car["eddy"] = None
    car["interference"] = []
    car["currents"] = []
    data["scenario"]["name"] = f"{scn.name}-ideal"
    return scenario_from_dict(data, source=scn.source)


def _bundled_dir() -> Any:
    return resources.files("magheading") / "scenarios"


def list_scenarios() -> list[tuple[str, str]]:
    """Bundled scenarios as ``(name, description)`` pairs, sorted by name."""
    out = []
    for entry in _bundled_dir().iterdir():
        if entry.name.endswith(".toml"):
            data = tomllib.loads(entry.read_text(encoding="utf-8"))
            info = data.get("scenario", {})
            out.append((entry.name[:-5], str(info.get("description", ""))))
    return sorted(out)


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load a bundled scenario by name (see :func:`list_scenarios`) or a TOML file by path.

    Raises
    ------
    ScenarioError
        Unknown name, unreadable TOML or invalid content (file and key named).
    """
    p = Path(name_or_path)
    if p.suffix.lower() == ".toml" or p.exists():
        if not p.exists():
            raise ScenarioError(f"{p}: no such scenario file")
        text = p.read_text(encoding="utf-8")
        source: Path = p
    else:
        entry = _bundled_dir() / f"{name_or_path}.toml"
        if not entry.is_file():
            names = ", ".join(n for n, _ in list_scenarios())
            raise ScenarioError(
                f"unknown scenario {str(name_or_path)!r} (bundled: {names}; or give a .toml path)"
            )
        text = entry.read_text(encoding="utf-8")
        source = Path(str(entry))
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{source}: not valid TOML: {exc}") from None
    return scenario_from_dict(data, source=source)


# --------------------------------------------------------------------------------------------
# simulation
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SimulationTruth:
    """Intermediate quantities of a simulation (for tests and analysis); arrays have N rows.

    Attributes
    ----------
    trajectory : magheading.trajectory.Trajectory
        The flown (true) trajectory.
    main_ned_nT, anomaly_ned_nT, temporal_ned_nT : ndarray, shape (N, 3)
        Parts of the Earth field in NED, nT.
    earth_body_nT : ndarray, shape (N, 3)
        Earth field in body axes ``H``, nT.
    sensor_field_nT : ndarray, shape (N, 3)
        Field at the magnetometer before the sensor's own errors, nT.
    A, p_nT : ndarray, shapes (N, 3, 3), (N, 3)
        Carrier coefficients (before the fluxgate's errors are folded in).
    A_eff, p_eff_nT : ndarray, shapes (N, 3, 3), (N, 3)
        Effective coefficients, carrier and sensor errors folded together (the truth columns).
    event_count : ndarray of int, shape (N,)
        Change events passed.
    carrier : CarrierModel
        The carrier model used (random draws resolved).
    saturated : ndarray of bool, shape (N, 3) or (N,)
        Fluxgate saturation flags.
    mag_time_s : ndarray, shape (N,)
        Instants at which the magnetometer sampled the field (row time minus delay and jitter).
    fluxgate : magheading.sensors.FluxgateModel or None
        The fluxgate model of the run (run-to-run delay and lag drawn).
    anomaly_grid : magheading.field.anomaly.AnomalyGrid or None
        The crustal anomaly map flown over (with vector components, at the lowest flight
        altitude or its survey altitude if higher); ``None`` for ``kind = "none"``.
    """

    trajectory: Any
    main_ned_nT: np.ndarray
    anomaly_ned_nT: np.ndarray
    temporal_ned_nT: np.ndarray
    earth_body_nT: np.ndarray
    sensor_field_nT: np.ndarray
    A: np.ndarray
    p_nT: np.ndarray
    A_eff: np.ndarray
    p_eff_nT: np.ndarray
    event_count: np.ndarray
    carrier: CarrierModel
    saturated: np.ndarray
    mag_time_s: np.ndarray | None = None
    fluxgate: Any = None
    anomaly_grid: Any = None


def _streams(seed: int) -> dict[str, np.random.Generator]:
    children = np.random.SeedSequence(seed).spawn(len(STREAMS))
    return {name: np.random.default_rng(s) for name, s in zip(STREAMS, children, strict=True)}


def stream(seed: int, name: str) -> np.random.Generator:
    """The random stream ``name`` (one of :data:`STREAMS`) of a simulation seed."""
    if name not in STREAMS:
        raise ScenarioError(f"unknown stream {name!r} (streams: {', '.join(STREAMS)})")
    return _streams(int(seed))[name]


@dataclass(frozen=True)
class TruthVariation:
    """How a Monte Carlo run redraws the truth of a scenario (:func:`vary_scenario`).

    Parameters
    ----------
    heading_uniform : bool
        Initial true heading uniform on [0°, 360°).
    speed_sigma : float
        Relative σ of the airspeed (clipped at ±3σ).
    bank_sigma_deg : float
        σ added to every bank angle, deg (result clipped to [5°, 60°]).
    amplitude_sigma : float
        Relative σ of S-turn heading amplitudes and manoeuvre amplitudes.
    duration_sigma : float
        Relative σ of straight, climb and compensation-leg durations.  The last straight of
        the plan absorbs the change, so every run has the scenario's duration (one time grid).
    position_sigma_deg : float
        σ of the start latitude and longitude, deg.
    induced_sigma, permanent_sigma_nT : float
        Prior of the carrier coefficients drawn per run (dimensionless, nT); a scenario that
        already draws its coefficients keeps its own prior.
    """

    heading_uniform: bool = True
    speed_sigma: float = 0.05
    bank_sigma_deg: float = 3.0
    amplitude_sigma: float = 0.1
    duration_sigma: float = 0.1
    position_sigma_deg: float = 0.05
    induced_sigma: float = 0.03
    permanent_sigma_nT: float = 2000.0

    def __post_init__(self) -> None:
        for name in ("speed_sigma", "bank_sigma_deg", "amplitude_sigma", "duration_sigma",
                     "position_sigma_deg", "induced_sigma", "permanent_sigma_nT"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise ScenarioError(f"TruthVariation.{name}: must be a number >= 0, got {v!r}")
        if self.speed_sigma >= 0.3:
            raise ScenarioError(f"TruthVariation.speed_sigma: must be < 0.3, got "
                                f"{self.speed_sigma}")


def vary_scenario(scn: Scenario, rng: np.random.Generator,
                  variation: TruthVariation | None = None) -> Scenario:
    """A scenario with its truth redrawn for one Monte Carlo run (see :class:`TruthVariation`).

    The flight plan is jittered (initial heading, speed, banks, amplitudes, durations, start
    position) with the total duration kept, and the carrier coefficients are drawn from a prior
    (``[carrier] random``).  Everything else (sensors, map kind, events, eddy, interference) is
    kept; their random parts are drawn by the simulation seed as always.

    Parameters
    ----------
    scn : Scenario
    rng : numpy.random.Generator
        Stream of the variation (campaigns use the run seed's ``trajectory`` stream).
    variation : TruthVariation, optional
        Defaults to ``TruthVariation()``.

    Returns
    -------
    Scenario
        Validated like any scenario; same source (relative map paths keep working).  Its plan
        lasts at least as long as the original; simulate it with ``minutes`` = the original
        duration to get the same time grid in every run.
    """
    from magheading.trajectory import plan_duration_s

    var = variation or TruthVariation()
    data = scn.spec.model_dump(mode="python")
    plan = data["plan"]

    def rel(sig: float) -> float:
        return float(np.clip(1.0 + sig * rng.standard_normal(), 1.0 - 3 * sig, 1.0 + 3 * sig))

    if var.heading_uniform:
        plan["start_heading_true_deg"] = float(rng.uniform(0.0, 360.0))
    plan["speed_mps"] = float(plan["speed_mps"]) * rel(var.speed_sigma)
    plan["start_lat_deg"] = float(np.clip(plan["start_lat_deg"] + var.position_sigma_deg
                                          * rng.standard_normal(), -88.0, 88.0))
    plan["start_lon_deg"] = float(plan["start_lon_deg"]
                                  + var.position_sigma_deg * rng.standard_normal())
    segs = [dict(sg) for sg in plan["segments"]]
    last_straight = max((i for i, sg in enumerate(segs)
                         if str(sg.get("type", "")).lower() == "straight"), default=None)
    for i, sg in enumerate(segs):
        kind = str(sg.get("type", "")).lower()
        for key in ("bank_deg", "turn_bank_deg"):
            if key in sg or (key == "bank_deg" and kind in ("turn", "orbit360", "s_turns")):
                base = float(sg.get(key, 30.0 if kind != "turn" else 25.0))
                sg[key] = float(np.clip(base + var.bank_sigma_deg * rng.standard_normal(),
                                        5.0, 60.0))
        for key in ("heading_amplitude_deg", "amplitude_deg", "pitch_amplitude_deg",
                    "roll_amplitude_deg", "yaw_amplitude_deg"):
            if key in sg and float(sg[key]) > 0:
                sg[key] = float(sg[key]) * rel(var.amplitude_sigma)
        if i != last_straight and kind in ("straight", "climb") and "duration_s" in sg:
            factor = rel(var.duration_sigma)
            sg["duration_s"] = float(sg["duration_s"]) * factor
            # a climb keeps its height change (same vertical speed × duration would change it)
            if kind == "climb":
                sg["vertical_speed_mps"] = float(sg["vertical_speed_mps"]) / factor
        if kind == "compensation_box" and "leg_s" in sg:
            sg["leg_s"] = float(sg["leg_s"]) * max(1.0, rel(var.duration_sigma))
    plan["segments"] = segs
    c = data["carrier"]
    if c.get("random") is None:
        c["A"] = None
        c["p_nT"] = None
        c["random"] = {"induced_sigma": var.induced_sigma,
                       "permanent_sigma_nT": var.permanent_sigma_nT}
    nominal = plan_duration_s(scn.plan)

    def build(d: dict[str, Any]) -> Scenario:
        return scenario_from_dict(d, source=scn.source)

    out = build(data)
    if last_straight is not None:
        # the last straight absorbs the duration change so every run has one time grid
        diff = nominal - plan_duration_s(out.plan)
        seg = segs[last_straight]
        new = float(seg["duration_s"]) + diff
        if new > 1.0:
            seg["duration_s"] = new
            out = build(data)
    got = plan_duration_s(out.plan)
    if got < nominal - 1e-6:
        # no straight could absorb it: end with a straight of the missing time (a longer plan
        # is cut to the nominal duration by the caller's ``minutes``)
        segs.append({"type": "straight", "duration_s": nominal - got})
        out = build(data)
    return out


def _carrier_model(c: CarrierSection, rng: np.random.Generator) -> CarrierModel:
    if c.random is not None:
        initial = random_coefficients(
            rng,
            induced_sigma=c.random.induced_sigma,
            permanent_sigma_nT=c.random.permanent_sigma_nT,
        )
    else:
        initial = PoissonCoefficients(
            np.zeros((3, 3)) if c.A is None else np.array(c.A),
            np.zeros(3) if c.p_nT is None else np.array(c.p_nT),
        )
    events = []
    for ev in c.events:
        if ev.random is not None:
            d = random_coefficients(
                rng,
                induced_sigma=ev.random.induced_sigma,
                permanent_sigma_nT=ev.random.permanent_sigma_nT,
            )
            events.append(ChangeEvent(ev.time_s, d.A, d.p_nT))
        else:
            events.append(
                ChangeEvent(
                    ev.time_s,
                    np.zeros((3, 3)) if ev.delta_A is None else np.array(ev.delta_A),
                    np.zeros(3) if ev.delta_p_nT is None else np.array(ev.delta_p_nT),
                )
            )
    # per-run spreads, drawn after the coefficients (so those draws stay what they were)
    eddy = None
    if c.eddy is not None:
        e = np.array(c.eddy.coefficients_s)
        if c.eddy.sigma_s > 0:
            e = e + rng.normal(0.0, c.eddy.sigma_s, size=(3, 3))
        eddy = EddyCurrentModel(e)
    interference = []
    for src in c.interference:
        f = np.array(src.field_nT)
        if src.field_sigma_nT > 0:
            f = f + rng.normal(0.0, src.field_sigma_nT, size=3)
        interference.append(InterferenceSource(src.on_s, src.off_s, f, src.noise_sigma_nT))
    currents = []
    for cur in c.currents:
        g = np.array(cur.gain_nT)
        if cur.gain_sigma_nT > 0:
            g = g + rng.normal(0.0, cur.gain_sigma_nT, size=3)
        currents.append(ManoeuvreCurrent(CurrentSignal(cur.signal), g, cur.tau_s))
    return CarrierModel(initial, tuple(events), eddy, tuple(interference), tuple(currents))


def _truncate(traj: Any, minutes: float | None) -> Any:
    if minutes is None:
        return traj
    if not (minutes > 0 and math.isfinite(minutes)):
        raise ScenarioError(f"minutes: must be > 0, got {minutes}")
    keep = traj.time_s <= minutes * 60.0 + 1e-9
    if keep.sum() < 2:
        raise ScenarioError(f"minutes: {minutes} leaves fewer than 2 samples")
    n = traj.time_s.size
    changes = {}
    for f in traj.__dataclass_fields__:
        v = getattr(traj, f)
        if isinstance(v, np.ndarray) and v.shape[:1] == (n,):
            changes[f] = v[keep]
    return replace(traj, **changes)


def _anomaly_grid(
    scn: Scenario, traj_full: Any, main_dir_ned: np.ndarray, rng: np.random.Generator
) -> Any:
    from magheading.field.anomaly import latlon_from_local, read_grid, synthetic_grid

    a = scn.spec.anomaly
    lowest = float(np.min(traj_full.alt_m))
    if isinstance(a, SyntheticAnomaly):
        # centred on the track's bounding box, four correlation lengths of margin on every side
        n_lo, n_hi = float(np.min(traj_full.north_m)), float(np.max(traj_full.north_m))
        e_lo, e_hi = float(np.min(traj_full.east_m)), float(np.max(traj_full.east_m))
        if a.size_m is None:
            margin = 8.0 * a.correlation_length_m
            size: tuple[float, float] = (
                a.spacing_m * math.ceil((e_hi - e_lo + margin) / a.spacing_m),
                a.spacing_m * math.ceil((n_hi - n_lo + margin) / a.spacing_m),
            )
        else:
            size = (a.size_m, a.size_m)
        lat_c, lon_c = latlon_from_local(
            0.5 * (e_lo + e_hi),
            0.5 * (n_lo + n_hi),
            scn.plan.start_lat_deg,
            scn.plan.start_lon_deg,
        )
        survey = a.survey_alt_m if a.survey_alt_m is not None else max(0.0, lowest - 300.0)
        grid = synthetic_grid(
            rng,
            rms_nT=a.rms_nT,
            correlation_length_m=a.correlation_length_m,
            spectral_slope=a.spectral_slope,
            size_m=size,
            spacing_m=a.spacing_m,
            alt_m=survey,
            origin_lat_deg=float(lat_c),
            origin_lon_deg=float(lon_c),
            dipoles=a.dipoles,
            field_direction_ned=main_dir_ned,
            name=f"{scn.name}-synthetic",
        )
    else:
        if scn.anomaly_path is None:  # pragma: no cover - scenario_from_dict always sets it
            raise ScenarioError(f"{scn.name}: anomaly kind 'file' without a resolved path")
        grid = read_grid(scn.anomaly_path)
    grid = grid.with_vector(main_dir_ned)
    if lowest > grid.alt_m:
        grid = grid.upward(lowest)
    return grid


def _versions() -> dict[str, str]:
    import importlib.metadata as md

    import magheading

    out = {"magheading": magheading.__version__, "numpy": np.__version__}
    for pkg in ("wmm-calculator", "ppigrf", "scipy"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            pass
    return out


class Simulator:
    """A scenario prepared once, producing flight records per seed quickly (Monte Carlo).

    Everything that does not depend on the seed is computed at construction: the trajectory,
    the UTC stamps, the main field along the track, the deterministic part of the temporal
    variation and — when ``anomaly_seed`` is given — the anomaly map and its samples along the
    track.  :meth:`simulate_with_truth` then only draws the random parts.

    Parameters
    ----------
    scenario : Scenario, str or Path
        A loaded scenario, a bundled scenario name or a TOML path.
    minutes : float, optional
        Keep only the first ``minutes`` of the flight (see :func:`simulate`).
    anomaly_seed : int, optional
        Draw the synthetic anomaly map once, from the ``anomaly`` stream of this seed, and use it
        for every run.  ``None`` (default): each run draws its own map from its own seed, exactly
        as :func:`simulate` does.  Maps read from files and ``kind = "none"`` are always fixed.

    Notes
    -----
    ``Simulator(s).simulate_with_truth(k)`` equals ``simulate_with_truth(s, seed=k)``
    bit for bit, and so does ``Simulator(s, anomaly_seed=k).simulate_with_truth(k)``.
    """

    def __init__(self, scenario: Scenario | str | Path, *, minutes: float | None = None,
                 anomaly_seed: int | None = None) -> None:
        from magheading.field.main import FieldModel, decimal_year, main_field
        from magheading.trajectory import generate_trajectory

        scn = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
        self.scenario = scn
        self.minutes = minutes
        self.anomaly_seed = None if anomaly_seed is None else int(anomaly_seed)
        traj_full = generate_trajectory(scn.plan, scn.rate_hz)
        traj = _truncate(traj_full, minutes)
        self._traj_full = traj_full
        self._traj = traj
        t = traj.time_s
        self._start = pd.Timestamp(scn.start_utc)
        utc = self._start + pd.to_timedelta(t, unit="s")
        self._utc_text = utc.strftime("%Y-%m-%dT%H:%M:%S.%fZ")
        years = np.asarray(decimal_year(utc.tz_convert(None).to_numpy()), dtype=float)
        self._model = FieldModel(scn.field_model)
        mf = main_field(traj.lat_deg, traj.lon_deg, traj.alt_m, years, self._model)
        self._main_ned = mf.vector_ned_nT
        self._main_dir0: np.ndarray | None = None
        if not isinstance(scn.spec.anomaly, NoAnomaly):
            m0 = main_field(scn.plan.start_lat_deg, scn.plan.start_lon_deg, scn.plan.start_alt_m,
                            years[0], self._model).vector_ned_nT
            self._main_dir0 = m0 / np.linalg.norm(m0)
        self._anomaly_fixed: np.ndarray | None = None
        self._grid_fixed: Any = None
        if isinstance(scn.spec.anomaly, NoAnomaly):
            self._anomaly_fixed = np.zeros((t.size, 3))
        elif isinstance(scn.spec.anomaly, FileAnomaly) or self.anomaly_seed is not None:
            seed = 0 if self.anomaly_seed is None else self.anomaly_seed
            self._grid_fixed, self._anomaly_fixed = self._anomaly_samples(
                _streams(seed)["anomaly"])
        self._temporal_fixed: np.ndarray | None = None
        if scn.temporal is None:
            self._temporal_fixed = np.zeros((t.size, 3))
        elif not scn.temporal.disturbance_sigma_nT > 0.0:
            self._temporal_fixed = self._temporal(None)
        self._versions = _versions()

    def _anomaly_samples(self, rng: np.random.Generator) -> tuple[Any, np.ndarray]:
        scn, traj = self.scenario, self._traj
        assert self._main_dir0 is not None
        anomaly = scn.spec.anomaly
        if isinstance(anomaly, NoAnomaly):
            raise RuntimeError("scenario has no anomaly section: there is no grid to sample")
        grid = _anomaly_grid(scn, self._traj_full, self._main_dir0, rng)
        return grid, np.asarray(grid.sample_ned(traj.lat_deg, traj.lon_deg, traj.alt_m,
                                                outside=anomaly.outside), dtype=float)

    def _temporal(self, rng: np.random.Generator | None) -> np.ndarray:
        from magheading.field.temporal import temporal_variation_ned

        traj, scn = self._traj, self.scenario
        return np.asarray(temporal_variation_ned(traj.time_s, scn.start_utc, traj.lat_deg,
                                                 traj.lon_deg, traj.alt_m, scn.temporal, rng),
                          dtype=float)

    def __len__(self) -> int:
        return int(self._traj.time_s.size)

    def _sensor_geometry(self, t_mag: np.ndarray, b_ned: np.ndarray, h_rows: np.ndarray, *,
                         rate: bool, signals: bool) -> dict[str, Any]:
        """Body-axis Earth field at the magnetometer's sampling instants (and what follows it).

        ``h`` (N, 3) nT: ``C_bn(attitude(t_mag)) · B(t_mag)`` with the attitude in closed form
        (:func:`magheading.trajectory.attitude_at`) and ``B`` interpolated linearly between
        rows; equal to ``h_rows`` when the instants are the row times.  ``rate`` (N, 3) nT/s:
        ``dH/dt`` by a ±1 ms central difference of that closed form (error ~1e-6 relative).
        ``signals``: the manoeuvre signals of :class:`magheading.carrier.CurrentSignal`.
        """
        from magheading.frames import dcm_nav_to_body
        from magheading.trajectory import G0_MPS2, attitude_at

        t = self._traj.time_s
        plan = self.scenario.plan

        def field_at(tt: np.ndarray) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
            att: tuple[np.ndarray, ...] = attitude_at(plan, tt)
            b = np.column_stack([np.interp(tt, t, b_ned[:, c]) for c in range(3)])
            return np.einsum("nij,nj->ni", dcm_nav_to_body(*att), b), att

        out: dict[str, Any] = {}
        att0: tuple[np.ndarray, ...]
        same = t_mag.shape == t.shape and np.array_equal(t_mag, t)
        if same:
            out["h"] = h_rows
            att0 = (self._traj.heading_rad, self._traj.pitch_rad, self._traj.roll_rad)
        else:
            out["h"], att0 = field_at(t_mag)
        if not (rate or signals):
            return out
        eps = 1e-3
        h_hi, att_hi = field_at(t_mag + eps)
        h_lo, att_lo = field_at(t_mag - eps)
        if rate:
            out["rate"] = (h_hi - h_lo) / (2.0 * eps)
        if signals:
            roll_rate = (att_hi[2] - att_lo[2]) / (2.0 * eps)
            pitch_rate = (att_hi[1] - att_lo[1]) / (2.0 * eps)
            pitch, roll = att0[1], att0[2]
            load = (np.cos(pitch) / np.cos(roll) + plan.speed_mps * pitch_rate / G0_MPS2 - 1.0)
            out["signals"] = {
                CurrentSignal.ABS_ROLL_RATE.value: np.abs(np.degrees(roll_rate)),
                CurrentSignal.ABS_PITCH_RATE.value: np.abs(np.degrees(pitch_rate)),
                CurrentSignal.BANK.value: np.degrees(roll),
                CurrentSignal.LOAD_FACTOR.value: load,
            }
        return out

    def simulate(self, seed: int | None = None) -> FlightRecord:
        """Flight record of one seed (the scenario's seed when ``None``)."""
        return self.simulate_with_truth(seed)[0]

    def simulate_with_truth(self, seed: int | None = None
                            ) -> tuple[FlightRecord, SimulationTruth]:
        """Flight record and intermediate truth of one seed (see :func:`simulate`)."""
        from magheading.frames import dcm_nav_to_body, wrap_angle, wrap_deg_360

        scn, traj = self.scenario, self._traj
        seed_used = scn.seed if seed is None else int(seed)
        rngs = _streams(seed_used)
        t = traj.time_s
        n = t.size
        main_ned = self._main_ned
        if self._anomaly_fixed is not None:
            grid, anom_ned = self._grid_fixed, self._anomaly_fixed
        else:
            grid, anom_ned = self._anomaly_samples(rngs["anomaly"])
        temp_ned = (self._temporal_fixed if self._temporal_fixed is not None
                    else self._temporal(rngs["temporal"]))
        b_ned = main_ned + anom_ned + temp_ned
        decl = np.arctan2(b_ned[:, 1], b_ned[:, 0])
        incl = np.arctan2(b_ned[:, 2], np.hypot(b_ned[:, 0], b_ned[:, 1]))
        total = np.linalg.norm(b_ned, axis=1)
        heading_mag = wrap_angle(traj.heading_rad - decl)

        c_bn = dcm_nav_to_body(traj.heading_rad, traj.pitch_rad, traj.roll_rad)
        h_body = np.einsum("nij,nj->ni", c_bn, b_ned)

        carrier = _carrier_model(scn.spec.carrier, rngs["carrier"])
        fluxgate = scn.fluxgate.drawn(rngs["fluxgate_timing"])
        t_mag = fluxgate.sample_times(t, rngs["fluxgate_timing"])
        geo = self._sensor_geometry(t_mag, b_ned, h_body,
                                    rate=carrier.eddy is not None,
                                    signals=bool(carrier.currents))
        r, a_car, p_car = carrier.field_at_sensor(t_mag, geo["h"], rngs["interference"],
                                                  rate_body_nT_s=geo.get("rate"),
                                                  signals=geo.get("signals"))
        events = carrier.event_count(t)
        dtemp = (fluxgate.temperature_change_K(t, traj.alt_m)
                 if fluxgate.has_temperature_drift else None)
        out = fluxgate.measure(t_mag, r, rngs["fluxgate"], temperature_change_K=dtemp,
                               rng_slow=rngs["fluxgate_slow"])
        mag = np.asarray(out.mag_nT, dtype=float)
        saturated = np.asarray(out.saturated)

        if dtemp is None:
            a_eff, p_eff = fluxgate.effective_poisson(a_car, p_car)
        else:
            a_eff, p_eff = fluxgate.effective_poisson_at(a_car, p_car, dtemp)

        att = scn.ins.measure(
            t, traj.heading_rad, traj.pitch_rad, traj.roll_rad, traj.yaw_rate_rad_s, rngs["ins"],
            rng_slow=rngs["ins_slow"],
        )

        cols: dict[str, Any] = {
            "time_s": t,
            "mag_x_nT": mag[:, 0],
            "mag_y_nT": mag[:, 1],
            "mag_z_nT": mag[:, 2],
            "pitch_deg": np.degrees(att.pitch_rad),
            "roll_deg": np.degrees(att.roll_rad),
            "yaw_rate_dps": np.degrees(att.yaw_rate_rad_s),
            "ins_yaw_deg": wrap_deg_360(np.degrees(att.ins_yaw_rad)),
            "lat_deg": traj.lat_deg,
            "lon_deg": traj.lon_deg,
            "alt_m": traj.alt_m,
            "time_utc": self._utc_text,
            "true_heading_mag_deg": wrap_deg_360(np.degrees(heading_mag)),
            "true_heading_deg": wrap_deg_360(np.degrees(traj.heading_rad)),
            "true_declination_deg": np.degrees(decl),
            "true_inclination_deg": np.degrees(incl),
            "true_field_nT": total,
        }
        flat = a_eff.reshape(n, 9)
        for j, name in enumerate(COEFF_NAMES):
            cols[f"true_{name}"] = flat[:, j]
        cols["true_P_nT"] = p_eff[:, 0]
        cols["true_Q_nT"] = p_eff[:, 1]
        cols["true_R_nT"] = p_eff[:, 2]
        cols["true_pitch_deg"] = np.degrees(traj.pitch_rad)
        cols["true_roll_deg"] = np.degrees(traj.roll_rad)
        cols["true_event"] = events.astype(np.int64)
        df = pd.DataFrame(cols)

        meta = {
            "scenario": scn.name,
            "description": scn.description,
            "seed": seed_used,
            "field_model": self._model.value,
            "start_utc": self._start.isoformat(),
            "rate_hz": scn.rate_hz,
            "minutes": self.minutes,
            "anomaly": scn.spec.anomaly.kind,
            "change_event_times_s": [e.time_s for e in carrier.events],
            "saturated_samples": int(np.any(saturated.reshape(n, -1), axis=1).sum()),
            "versions": dict(self._versions),
            "source": f"simulate:{scn.name}",
            "generator": generator_metadata(scn, fluxgate, carrier, t_mag - t),
        }
        record = FlightRecord(df, meta)
        truth = SimulationTruth(
            trajectory=traj,
            main_ned_nT=main_ned.copy(),
            anomaly_ned_nT=anom_ned.copy(),
            temporal_ned_nT=temp_ned.copy(),
            earth_body_nT=h_body,
            sensor_field_nT=r,
            A=a_car,
            p_nT=p_car,
            A_eff=a_eff,
            p_eff_nT=p_eff,
            event_count=events,
            carrier=carrier,
            saturated=saturated,
            mag_time_s=t_mag,
            fluxgate=fluxgate,
            anomaly_grid=grid,
        )
        return record, truth


def _jsonable(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, tuple | list):
        return [_jsonable(x) for x in v]
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    if isinstance(v, np.generic):
        return v.item()
    return v


def generator_metadata(scn: Scenario, fluxgate: Any, carrier: CarrierModel,
                       time_offset_s: np.ndarray) -> dict[str, Any]:
    """What a simulated record contains beyond the Poisson model (the record's ``generator``).

    Parameters
    ----------
    scn : Scenario
    fluxgate : magheading.sensors.FluxgateModel
        The fluxgate model of the run (run-to-run values drawn).
    carrier : CarrierModel
        The carrier of the run (random draws resolved).
    time_offset_s : ndarray, shape (N,)
        Magnetometer sampling instant minus row time, s.

    Returns
    -------
    dict
        JSON-ready: ``ins_preset``, ``fluxgate_preset``, ``ins`` and ``fluxgate`` (every
        parameter, angles in rad where the model holds rad), ``carrier`` (eddy matrix in s,
        interference sources, manoeuvre currents), ``mag_time_offset_s`` (mean, std),
        ``spreads`` (the run-to-run σ of delay and lag the values were drawn with),
        ``speed_mps`` and ``terms``: one human-readable line per realistic term present.
    """
    ins = scn.ins
    fl = fluxgate
    terms: list[str] = []
    off_mean, off_std = float(np.mean(time_offset_s)), float(np.std(time_offset_s))
    if off_mean != 0.0 or off_std != 0.0:
        terms.append(f"magnetometer delayed {-off_mean * 1e3:.1f} ms against the attitude time "
                     f"stamps, jitter {off_std * 1e3:.1f} ms rms")
    if fl.lag_tau_s > 0:
        terms.append(f"fluxgate first-order lag, time constant {fl.lag_tau_s:.3f} s")
    if carrier.eddy is not None:
        e = carrier.eddy.coefficients_s
        terms.append("Tolles–Lawson eddy currents E·dH/dt (body-frame rate of change of the "
                     f"Earth field), max |E| = {np.max(np.abs(e)) * 1e3:.2f} ms")
    for src in carrier.interference:
        terms.append(f"switched-load interference step {np.round(src.field_nT, 1).tolist()} nT "
                     f"on {src.on_s:g}–{src.off_s:g} s"
                     + (f" (+{src.noise_sigma_nT:g} nT white)" if src.noise_sigma_nT else ""))
    for cur in carrier.currents:
        terms.append(f"manoeuvre-following current on {cur.signal.value}: "
                     f"{np.round(cur.gain_nT, 2).tolist()} nT per unit, lag {cur.tau_s:g} s")
    if fl.has_temperature_drift:
        terms.append(f"temperature drift of bias ({list(fl.temp_bias_nT_per_K)} nT/K) and scale "
                     f"({list(fl.temp_scale_ppm_per_K)} ppm/K): +{fl.temp_rise_K:g} K warm-up "
                     f"(τ {fl.temp_tau_s:g} s), {fl.temp_lapse_K_per_km:g} K/km")
    if fl.flicker_sigma_nT > 0:
        terms.append(f"1/f noise {fl.flicker_sigma_nT:g} nT rms over {fl.flicker_min_hz:g}–"
                     f"{fl.flicker_max_hz:g} Hz")
    if fl.gm_sigma_nT > 0:
        terms.append(f"fluxgate Gauss–Markov noise {fl.gm_sigma_nT:g} nT, τ {fl.gm_tau_s:g} s")
    if fl.quantum_nT > 0:
        terms.append(f"quantization {fl.quantum_nT:g} nT")
    if not ins.heading_rate_is_perfect:
        terms.append(f"heading rate: ARW {ins.gyro_arw_deg_rth:g} °/√h, bias instability "
                     f"(Gauss–Markov) {ins.gyro_bias_gm_sigma_dph:g} °/h τ "
                     f"{ins.gyro_bias_gm_tau_s:g} s, turn-on bias σ {ins.gyro_turn_on_sigma_dph:g}"
                     f" °/h, constant {ins.gyro_bias_dps:g} °/s"
                     + (f", scale factor {100 * ins.gyro_scale_factor:g} %"
                        if ins.gyro_scale_factor else ""))
    if ins.attitude_gm_sigma_deg or ins.attitude_schuler_sigma_deg or \
            ins.attitude_turn_on_sigma_deg:
        terms.append(f"attitude errors: white {ins.attitude_noise_deg:g}°, Gauss–Markov "
                     f"{ins.attitude_gm_sigma_deg:g}° τ {ins.attitude_gm_tau_s:g} s, Schuler "
                     f"{ins.attitude_schuler_sigma_deg:g}°, turn-on {ins.attitude_turn_on_sigma_deg:g}°")
    import dataclasses

    return _jsonable({
        "ins_preset": scn.spec.ins.get("preset", DEFAULT_INS_PRESET),
        "fluxgate_preset": scn.spec.fluxgate.get("preset", DEFAULT_FLUXGATE_PRESET),
        "ins": dataclasses.asdict(ins),
        "fluxgate": dataclasses.asdict(fl),
        "carrier": {
            "eddy_coefficients_s": (None if carrier.eddy is None
                                    else carrier.eddy.coefficients_s),
            "eddy_sigma_s": (scn.spec.carrier.eddy.sigma_s if scn.spec.carrier.eddy else 0.0),
            "interference": [{"on_s": x.on_s, "off_s": x.off_s, "field_nT": x.field_nT,
                              "field_sigma_nT": spec_x.field_sigma_nT,
                              "noise_sigma_nT": x.noise_sigma_nT}
                             for x, spec_x in zip(carrier.interference,
                                                  scn.spec.carrier.interference, strict=True)],
            "currents": [{"signal": x.signal.value, "gain_nT": x.gain_nT, "tau_s": x.tau_s,
                          "gain_sigma_nT": spec_x.gain_sigma_nT}
                         for x, spec_x in zip(carrier.currents, scn.spec.carrier.currents,
                                              strict=True)],
            "random_coefficients": (None if scn.spec.carrier.random is None
                                    else scn.spec.carrier.random.model_dump()),
        },
        "mag_time_offset_s": {"mean": off_mean, "std": off_std},
        "spreads": {"delay_sigma_s": scn.fluxgate.delay_sigma_s,
                    "lag_sigma_s": scn.fluxgate.lag_sigma_s},
        "speed_mps": scn.plan.speed_mps,
        "terms": terms,
    })


def simulate_with_truth(
    scenario: Scenario | str | Path, *, seed: int | None = None, minutes: float | None = None
) -> tuple[FlightRecord, SimulationTruth]:
    """Simulate a flight and also return the intermediate truth (see :func:`simulate`).

    For many seeds of one scenario, prepare a :class:`Simulator` once instead.
    """
    scn = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    seed_used = scn.seed if seed is None else int(seed)
    return Simulator(scn, minutes=minutes, anomaly_seed=seed_used).simulate_with_truth(seed_used)


def simulate(
    scenario: Scenario | str | Path, *, seed: int | None = None, minutes: float | None = None
) -> FlightRecord:
    """Simulate a flight record from a scenario.

    Steps: trajectory (true heading, pitch, roll, position) → main field along the track (one
    batched call) → anomaly vector from the map continued to flight altitude → temporal
    variation → Earth field ``B`` in NED; declination ``D``, inclination ``I`` and total ``T``
    of ``B`` give the truth and the magnetic heading ``ψ_m = ψ − D`` → body field
    ``H = C_bn(ψ, ϑ, γ) B`` (equal to ``C_bn(ψ_m, ϑ, γ) T_m``) → carrier field
    ``(I + A) H + p`` with events, eddy currents and interference → fluxgate errors → INS model.

    Parameters
    ----------
    scenario : Scenario, str or Path
        A loaded scenario, a bundled scenario name or a TOML path.
    seed : int, optional
        Overrides the scenario's seed.
    minutes : float, optional
        Keep only the first ``minutes`` of the flight.  The anomaly map is sized for the full
        flight, so it is the same map whatever ``minutes`` is.

    Returns
    -------
    FlightRecord
        Canonical columns, the truth columns (``true_a … true_R_nT`` are the *effective*
        coefficients: carrier and fluxgate errors folded together), ``true_pitch_deg``,
        ``true_roll_deg`` and ``true_event`` (number of change events passed).  ``ins_yaw_deg``
        and ``yaw_rate_dps`` refer to the TRUE heading as an INS outputs it.
    """
    return simulate_with_truth(scenario, seed=seed, minutes=minutes)[0]
