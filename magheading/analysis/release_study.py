"""The payload-release study (issue 4): change-following filters in a Monte Carlo campaign.

For each run ``i`` (seed from child ``i`` of ``SeedSequence(master_seed).spawn(runs)``) the
bundled ``payload-release`` scenario is simulated twice: with its change event (to measure
detection delay and heading error after the change) and with the event removed (to count false
alarms and measure steady-state error).  Every method of :class:`ChangeMethod` is run on the same
record from one shared start of the heading filter; ``KNOWN_TIME`` is the oracle that knows the
simulated change time.  The posterior Cramér–Rao bound with the known change time (jump
covariance added at the change) comes from :func:`magheading.analysis.bounds.pcrb`.

Metrics per method: heading RMSE before the change (after the start window), 0–60 s and
60–300 s after it; detection delay (median and 90th percentile) of the first declared change
after the true one; false alarms per flight-hour on the runs without change (and declarations
before the true change on the runs with it).
"""

from __future__ import annotations

import json
import math
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "ReleaseStudyConfig",
    "release_scenario",
    "resolve_event_time",
    "run_release_study",
    "study_markdown",
    "write_study",
    "METHODS",
]

WINDOWS_S = {"before": (None, 0.0), "after_0_60": (0.0, 60.0), "after_60_300": (60.0, 300.0)}


def _methods() -> tuple[Any, ...]:
    from ..estimation.switching import ChangeMethod

    return (ChangeMethod.NONE, ChangeMethod.KNOWN_TIME, ChangeMethod.SWITCHING,
            ChangeMethod.EKF_CUSUM, ChangeMethod.GLR)


METHODS = ("none", "known-time", "switching", "ekf-cusum", "glr")


@dataclass(frozen=True)
class ReleaseStudyConfig:
    """What the study runs.

    Parameters
    ----------
    runs : int
        Monte Carlo runs (each: one flight with and one without the change).
    master_seed : int
    scenario : str
        Bundled scenario name or TOML path (must have exactly one carrier event).
    minutes : float | None
        Truncate the flights (None: full scenario).  When the scenario's change falls after
        the end (or within 60 s of it), it is moved inside the flight (see
        :func:`resolve_event_time`).
    event_time_s : float | None
        Move the change to this time (None: the scenario's).
    switching : SwitchingConfig | None
        Tuning shared by all methods (None: defaults).
    """

    runs: int = 20
    master_seed: int = 2026
    scenario: str = "payload-release"
    minutes: float | None = None
    event_time_s: float | None = None
    switching: Any = None
    methods: tuple[str, ...] = field(default=METHODS)

    def __post_init__(self) -> None:
        if self.runs < 1:
            raise ValueError(f"ReleaseStudyConfig.runs must be >= 1, got {self.runs}")
        if self.minutes is not None and not self.minutes > 0:
            raise ValueError(f"ReleaseStudyConfig.minutes must be > 0, got {self.minutes}")
        bad = set(self.methods) - set(METHODS)
        if bad:
            raise ValueError(f"ReleaseStudyConfig.methods: unknown {sorted(bad)} (have {METHODS})")


def release_scenario(name: str = "payload-release", event_times_s: tuple[float, ...] | None = None,
                     keep_events: bool = True) -> Any:
    """The scenario with its change events moved (``event_times_s``) or removed.

    ``event_times_s`` gives the time of each event of the scenario in order (extra times repeat
    the last event's jump); ``keep_events=False`` removes them all.
    """
    from ..scenario import load_scenario, scenario_from_dict

    p = Path(name)
    if p.suffix.lower() == ".toml":
        text = p.read_text(encoding="utf-8")
    else:
        entry = resources.files("magheading") / "scenarios" / f"{name}.toml"
        if not entry.is_file():
            return load_scenario(name)  # raises the proper error
        text = entry.read_text(encoding="utf-8")
    data = tomllib.loads(text)
    events = list(data.get("carrier", {}).get("events", []))
    if not keep_events:
        events = []
    elif event_times_s is not None:
        if not events:
            raise ValueError(f"scenario {name}: has no carrier event to move")
        new = []
        for i, t in enumerate(event_times_s):
            ev = dict(events[min(i, len(events) - 1)])
            ev["time_s"] = float(t)
            new.append(ev)
        events = new
    data.setdefault("carrier", {})["events"] = events
    return scenario_from_dict(data, source=name)


#: Shortest stretch of flight the study needs before the change (after the start window) and
#: after it (the first metric window), s.
MIN_BEFORE_S = 30.0
MIN_AFTER_S = 60.0


def resolve_event_time(cfg: ReleaseStudyConfig) -> tuple[float, str | None]:
    """The change time the study uses, and a note when it is not the scenario's.

    The change must leave the start window of the filters plus :data:`MIN_BEFORE_S` before
    it and :data:`MIN_AFTER_S` of flight after it.  A scenario change that does not (typically
    after the end of a flight shortened by ``minutes``) is moved to the latest time that leaves
    the whole last metric window (300 s) after it, or the earliest allowed when the flight is
    shorter; a given ``event_time_s`` that does not, a scenario without a change event, or a
    flight too short for any, raise :class:`ValueError` with what to change.
    """
    from ..estimation.switching import SwitchingConfig
    from ..trajectory import plan_duration_s

    sc = release_scenario(cfg.scenario)
    events = list(sc.spec.carrier.events)
    if not events:
        raise ValueError(f"scenario {cfg.scenario}: has no carrier change event "
                         "([[carrier.events]]); the study needs one (payload-release has one)")
    duration = plan_duration_s(sc.plan)
    if cfg.minutes is not None:
        duration = min(duration, 60.0 * cfg.minutes)
    start_s = float((cfg.switching or SwitchingConfig()).filter.start_window_s)
    lo, hi = start_s + MIN_BEFORE_S, duration - MIN_AFTER_S
    if hi < lo:
        need = (lo + MIN_AFTER_S) / 60.0
        raise ValueError(
            f"a {duration / 60.0:.3g}-min flight is too short for the study: the change needs "
            f"the {start_s:g}-s start window and {MIN_BEFORE_S:g} s before it and "
            f"{MIN_AFTER_S:g} s after it (minutes >= {math.ceil(need * 10) / 10:g})")
    if cfg.event_time_s is not None:
        t = float(cfg.event_time_s)
        if not lo <= t <= hi:
            raise ValueError(f"event time {t:g} s: must lie in [{lo:g}, {hi:g}] s for this "
                             f"{duration / 60.0:.3g}-min flight")
        return t, None
    t0 = float(events[0].time_s)
    if lo <= t0 <= hi:
        return t0, None
    t = max(lo, min(t0, duration - WINDOWS_S["after_60_300"][1]))
    return t, (f"the scenario's change at {t0:g} s leaves less than {MIN_AFTER_S:g} s of the "
               f"{duration / 60.0:.3g}-min flight after it: moved to {t:g} s")


def _heading_error_rad(frame: Any, record: Any) -> np.ndarray:
    from ..frames import wrap_angle

    est = np.radians(frame["heading_mag_deg"].to_numpy(float))
    tru = np.radians(record.column("true_heading_mag_deg"))
    return np.asarray(wrap_angle(est - tru))


def _window_mask(t: np.ndarray, t_change: float, t_start: float, lo: float | None,
                 hi: float) -> np.ndarray:
    if lo is None:
        return (t >= t_start) & (t < t_change)
    return (t >= t_change + lo) & (t < t_change + hi)


def _one_run(cfg: ReleaseStudyConfig, index: int, keep_figure: bool,
             step: Callable[[], None] | None = None) -> dict[str, Any]:
    from ..estimation.inputs import prepare_inputs
    from ..estimation.switching import (
        ChangeMethod,
        SwitchingConfig,
        estimate_switching,
        jump_covariance,
        start_filter,
    )
    from ..scenario import simulate
    from .bounds import pcrb

    scfg = cfg.switching or SwitchingConfig()
    seed = int(np.random.SeedSequence(cfg.master_seed).spawn(cfg.runs)[index]
               .generate_state(1)[0])
    ev_times = None if cfg.event_time_s is None else (cfg.event_time_s,)
    out: dict[str, Any] = {"seed": seed, "methods": {}}
    for with_change in (True, False):
        sc = release_scenario(cfg.scenario, ev_times, keep_events=with_change)
        rec = simulate(sc, seed=seed, minutes=cfg.minutes)
        inputs = prepare_inputs(rec)
        t = inputs.time_s
        ev = rec.column("true_event") if "true_event" in rec.data else np.zeros(len(t))
        idx = np.flatnonzero(np.diff(ev) != 0) + 1
        t_change = float(t[idx[0]]) if (with_change and idx.size) else None
        started = start_filter(inputs, scfg.filter)
        t_start = float(t[started.start])
        hours = float(t[-1] - t_start) / 3600.0
        for name in cfg.methods:
            method = ChangeMethod(name)
            known: tuple[float, ...] = ()
            if method is ChangeMethod.KNOWN_TIME:
                if t_change is None:
                    continue
                known = (t_change,)
            frame, events = estimate_switching(rec, method, scfg, event_times_s=known,
                                               inputs=inputs, started=started)
            err = _heading_error_rad(frame, rec)
            m = out["methods"].setdefault(name, {})
            det_t = np.array([e.time_s for e in events])
            if t_change is not None:
                for w, (lo, hi) in WINDOWS_S.items():
                    mask = _window_mask(t, t_change, t_start, lo, hi)
                    m[f"sse_{w}"] = float(np.sum(err[mask] ** 2))
                    m[f"n_{w}"] = int(mask.sum())
                after = det_t[det_t >= t_change]
                m["delay_s"] = float(after[0] - t_change) if after.size else None
                m["early_alarms"] = int(np.sum(det_t < t_change))
                m["hours_before"] = float(t_change - t_start) / 3600.0
                if keep_figure and index == 0:
                    m["trace"] = {"time_s": t.tolist()[::5],
                                  "heading_error_deg": np.degrees(err).tolist()[::5],
                                  "change_prob": frame["change_prob"].to_numpy().tolist()[::5],
                                  "sigma_deg": frame["heading_mag_sigma_deg"].tolist()[::5]}
            else:
                steady = t >= t_start
                m["false_alarms"] = int(len(events))
                m["hours_nochange"] = hours
                m["sse_steady"] = float(np.sum(err[steady] ** 2))
                m["n_steady"] = int(steady.sum())
            if step is not None:
                step()
        if t_change is not None:
            bound = pcrb(rec, inputs, scfg.filter, jump_covariance(scfg.filter.layout, scfg))
            b = bound[:, 0]
            pc = out["methods"].setdefault("pcrb", {})
            for w, (lo, hi) in WINDOWS_S.items():
                mask = _window_mask(t, t_change, t_start, lo, hi)
                pc[f"sse_{w}"] = float(np.sum(b[mask] ** 2))
                pc[f"n_{w}"] = int(mask.sum())
            out["t_change_s"] = t_change
        if step is not None:
            step()
    return out


def _summarize(runs: list[dict[str, Any]], methods: tuple[str, ...]) -> dict[str, Any]:
    table: dict[str, Any] = {}
    for name in (*methods, "pcrb"):
        rows = [r["methods"][name] for r in runs if name in r["methods"]]
        s: dict[str, Any] = {}
        for w in (*WINDOWS_S, "steady"):
            sse = sum(r.get(f"sse_{w}", 0.0) for r in rows)
            n = sum(r.get(f"n_{w}", 0) for r in rows)
            s[f"rmse_{w}_deg"] = float(np.degrees(np.sqrt(sse / n))) if n else None
        if name not in ("pcrb", "none", "known-time"):
            d = [r["delay_s"] for r in rows if r.get("delay_s") is not None]
            s["detected"] = len(d)
            s["delay_median_s"] = float(np.median(d)) if d else None
            s["delay_p90_s"] = float(np.percentile(d, 90)) if d else None
        if name not in ("pcrb", "known-time"):
            fa = sum(r.get("false_alarms", 0) for r in rows)
            hrs = sum(r.get("hours_nochange", 0.0) for r in rows)
            early = sum(r.get("early_alarms", 0) for r in rows)
            hb = sum(r.get("hours_before", 0.0) for r in rows)
            s["false_alarms"] = int(fa + early)
            s["flight_hours"] = float(hrs + hb)
            s["false_alarms_per_hour"] = float((fa + early) / (hrs + hb)) if hrs + hb else None
        table[name] = s
    return table


def run_release_study(
    config: ReleaseStudyConfig | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Run the study; returns ``{"config", "table", "runs", "trace"}`` (JSON-ready).

    ``progress(done, total)`` is called as the work advances: ``total`` counts, per run, each
    method on the flight with and on the flight without the change, plus the bound, so a run
    of one flight reports several steps.  The change time is :func:`resolve_event_time`'s
    (``config["event_time_s"]``, with its note in ``config["notes"]``).
    """
    from dataclasses import replace

    cfg = config or ReleaseStudyConfig()
    t_event, note = resolve_event_time(cfg)
    cfg = replace(cfg, event_time_s=t_event)
    per_run = 2 * len(cfg.methods) + 1  # known-time is not run on the flight without change
    per_run -= 1 if "known-time" in cfg.methods else 0
    total = cfg.runs * (per_run + 1)
    done = 0

    def step() -> None:
        nonlocal done
        done += 1
        if progress is not None:
            progress(min(done, total), total)

    if progress is not None:
        progress(0, total)
    runs = []
    for i in range(cfg.runs):
        runs.append(_one_run(cfg, i, keep_figure=True, step=step))
    if progress is not None:
        progress(total, total)
    trace = {k: v.pop("trace") for k, v in runs[0]["methods"].items() if "trace" in v}
    for r in runs[1:]:
        for v in r["methods"].values():
            v.pop("trace", None)
    return {
        "config": {"runs": cfg.runs, "master_seed": cfg.master_seed, "scenario": cfg.scenario,
                   "minutes": cfg.minutes, "methods": list(cfg.methods),
                   "event_time_s": t_event, "notes": [note] if note else []},
        "table": _summarize(runs, cfg.methods),
        "runs": runs,
        "trace": trace,
        "t_change_s": runs[0].get("t_change_s"),
    }


def _fmt(v: Any, p: int = 3) -> str:
    if v is None:
        return "–"
    if isinstance(v, int):
        return str(v)
    return f"{v:.{p}f}"


def study_markdown(study: dict[str, Any]) -> str:
    """Markdown table of a study result."""
    c = study["config"]
    lines = [
        f"# Payload-release study ({c['runs']} runs, scenario {c['scenario']}, "
        f"seed {c['master_seed']})",
        "",
        "Heading RMSE (deg) before the change, 0–60 s and 60–300 s after it, and on the flights "
        "without change (steady); detection delay of the first declaration after the change; "
        "false alarms on the flights without change plus declarations before the change.",
        "",
        "| method | before | 0–60 s | 60–300 s | steady | delay median s | delay p90 s "
        "| detected | false alarms | per flight-hour |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, s in study["table"].items():
        lines.append(
            f"| {name} | {_fmt(s.get('rmse_before_deg'), 4)} | {_fmt(s.get('rmse_after_0_60_deg'), 4)}"
            f" | {_fmt(s.get('rmse_after_60_300_deg'), 4)} | {_fmt(s.get('rmse_steady_deg'), 4)}"
            f" | {_fmt(s.get('delay_median_s'), 2)} | {_fmt(s.get('delay_p90_s'), 2)}"
            f" | {_fmt(s.get('detected'))} | {_fmt(s.get('false_alarms'))}"
            f" | {_fmt(s.get('false_alarms_per_hour'), 3)} |")
    lines += ["", "`known-time` is the oracle (covariance restoration at the true change time); "
              "`pcrb` is the posterior Cramér–Rao bound with the known change time.  – : not "
              "applicable (no detector, or not run on the flights without change) or no sample "
              "in that window.", ""]
    if c.get("event_time_s") is not None:
        lines.insert(1, "")
        lines.insert(2, f"Change at {c['event_time_s']:g} s"
                     + (f" of {c['minutes']:g}-min flights" if c.get("minutes") else "") + "."
                     + "".join(f"  Note: {n}." for n in c.get("notes", [])))
    return "\n".join(lines)


def plot_study(study: dict[str, Any], path: str | Path) -> Path:
    """Figure: heading error and change probability of run 0 around the change.

    Drawn on a bare :class:`matplotlib.figure.Figure` (Agg canvas, no pyplot state).  Without
    a trace (no change inside the flight) the panels say so instead of staying empty.
    """
    from matplotlib.figure import Figure

    tc = study.get("t_change_s")
    fig = Figure(figsize=(9, 6), layout="constrained")
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    trace = study.get("trace") or {}
    t_end = 300.0
    for name, tr in trace.items():
        t = np.asarray(tr["time_s"], float) - (tc or 0.0)
        t_end = float(t[-1]) if t.size else t_end
        ax1.plot(t, tr["heading_error_deg"], label=name, lw=0.8)
        ax2.plot(t, tr["change_prob"], label=name, lw=0.8)
    if trace:
        x0, x1 = max(-60.0, -(tc or 0.0)), min(300.0, t_end)
        shown = [np.asarray(tr["heading_error_deg"], float)[
            (np.asarray(tr["time_s"], float) - (tc or 0.0) >= x0)
            & (np.asarray(tr["time_s"], float) - (tc or 0.0) <= x1)] for tr in trace.values()]
        err = np.abs(np.concatenate(shown))
        err = err[np.isfinite(err)]
        lim = float(np.percentile(err, 99)) * 1.2 if err.size else 1.0
        ax1.set_ylim(-max(lim, 0.1), max(lim, 0.1))
        ax1.legend(fontsize=8, ncol=len(trace))
        ax1.set_xlim(x0, x1)
        for ax in (ax1, ax2):
            ax.axvline(0.0, color="k", lw=0.6, ls="--")
            ax.grid(alpha=0.3)
    else:
        for ax in (ax1, ax2):
            ax.text(0.5, 0.5, "no change inside the flight: nothing to show", ha="center",
                    va="center", transform=ax.transAxes)
    ax1.set_ylabel("heading error, deg")
    ax2.set_ylabel("change_prob")
    ax2.set_xlabel("time after the change, s")
    fig.suptitle(f"Payload-release study, run 0 (change at {tc:g} s)" if tc is not None
                 else "Payload-release study, run 0")
    path = Path(path)
    fig.savefig(path, dpi=120)
    return path


def write_study(study: dict[str, Any], directory: str | Path) -> dict[str, Path]:
    """Write ``release_study.json``, ``release_study.md`` and ``release_study.png``."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    paths = {"json": d / "release_study.json", "md": d / "release_study.md",
             "png": d / "release_study.png"}
    paths["json"].write_text(json.dumps(study, indent=1), encoding="utf-8")
    paths["md"].write_text(study_markdown(study), encoding="utf-8")
    plot_study(study, paths["png"])
    return paths
