"""Error budget of a scenario: what each realism term of the simulator costs the filter.

Every Monte Carlo run of a campaign (:mod:`.montecarlo`, truth redrawn per run) is simulated
again with one realism term removed at a time, with the same seed, so the other terms draw the
same errors (the simulator keeps one named random stream per source).  The filter runs on each
version; the table gives, per term, the heading RMSE after ``after_s`` pooled over the runs
(root mean square over runs and time), the mean σ, the mean heading NEES and the term's share
in quadrature, ``sqrt(max(0, RMSE_all² − RMSE_without²))``.  Shares of correlated terms do not
add up exactly; the table says what removing each one alone gains.

Terms (:class:`Term`): the carrier's switched loads, manoeuvre currents and eddy currents; the
fluxgate's lag and delay, its temperature drift, its 1/f noise and quantization; the INS
errors (the ``ideal`` preset — a perfect heading rate, no correlated attitude errors — with the
scenario's own white attitude noise).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["Term", "BudgetRow", "without_term", "error_budget", "budget_markdown"]


class Term(enum.StrEnum):
    """A realism term of the simulator that :func:`without_term` can remove."""

    SWITCHED_LOADS = "switched-loads"
    MANOEUVRE_CURRENTS = "manoeuvre-currents"
    EDDY = "eddy"
    LAG_DELAY = "lag-delay"
    TEMPERATURE = "temperature"
    FLICKER = "flicker"
    INS = "ins"


def without_term(scenario: Any, term: Term) -> Any:
    """The scenario with one realism term removed (a new validated :class:`Scenario`)."""
    from magheading.scenario import scenario_from_dict

    d = scenario.spec.model_dump(mode="python")
    car = d["carrier"]
    flux = dict(d.get("fluxgate", {}))
    term = Term(term)
    if term is Term.SWITCHED_LOADS:
        car["interference"] = []
    elif term is Term.MANOEUVRE_CURRENTS:
        car["currents"] = []
    elif term is Term.EDDY:
        car["eddy"] = None
    elif term is Term.LAG_DELAY:
        flux.update(lag_tau_s=0.0, lag_sigma_s=0.0, delay_s=0.0, delay_sigma_s=0.0,
                    delay_jitter_s=0.0)
    elif term is Term.TEMPERATURE:
        flux.update(temp_bias_nT_per_K=(0.0, 0.0, 0.0), temp_scale_ppm_per_K=(0.0, 0.0, 0.0))
    elif term is Term.FLICKER:
        flux.update(flicker_sigma_nT=0.0, quantum_nT=0.0)
    elif term is Term.INS:
        # the ideal preset's own white noise (0.05°) is more than a tactical unit's (0.02°):
        # keep the scenario's white level, so that the term is the correlated attitude errors
        # and the heading-rate errors, not a swap of white noise
        d["ins"] = {**d.get("ins", {}), "preset": "ideal",
                    "attitude_noise_deg": float(scenario.ins.attitude_noise_deg)}
    d["fluxgate"] = flux
    return scenario_from_dict(d, source=scenario.source)


@dataclass(frozen=True)
class BudgetRow:
    """One line of the budget: the scenario as is (``removed`` None) or without one term.

    ``rmse_deg`` and ``pcrb_deg`` are pooled over runs and time after ``after_s``;
    ``share_deg`` is the term's share in quadrature (None for the full scenario).
    """

    removed: Term | None
    rmse_deg: float
    mean_sigma_deg: float
    mean_nees: float
    inside_2sigma: float
    share_deg: float | None
    runs: int

    @property
    def label(self) -> str:
        return "nothing (all terms)" if self.removed is None else self.removed.value


def _run(scenario: Any, seed: int, minutes: float, config: Any,
         after_s: float) -> tuple[np.ndarray, np.ndarray]:
    from magheading.estimation.ekf import run_filter
    from magheading.estimation.inputs import prepare_inputs
    from magheading.frames import wrap_angle
    from magheading.scenario import Simulator

    record, _ = Simulator(scenario, minutes=minutes).simulate_with_truth(seed)
    res = run_filter(prepare_inputs(record), config)
    t = record.time_s
    keep = t - t[0] >= after_s
    err = wrap_angle(res.x[:, 0] - np.radians(record.column("true_heading_mag_deg")))
    return err[keep], res.sigma[keep, 0]


def error_budget(
    scenario: str,
    runs: int,
    terms: Sequence[Term] = tuple(Term),
    *,
    seed: int | None = None,
    minutes: float | None = None,
    config: Any = None,
    after_s: float = 300.0,
    progress: Callable[[int, int], None] | None = None,
) -> list[BudgetRow]:
    """Heading error of the default filter with each realism term removed (module docstring).

    Parameters
    ----------
    scenario : str
        Bundled scenario name or TOML path.
    runs : int
        Monte Carlo runs over the truth (≥ 1); run ``i`` is run ``i`` of a campaign with the
        same master seed.
    terms : sequence of Term
        Terms to remove one at a time (default: all).
    seed : int, optional
        Master seed (default: the scenario's).
    minutes : float, optional
        Keep only the first minutes of the flight.
    config : FilterConfig, optional
        Filter tuning (default ``FilterConfig()``: the anchored filter).
    after_s : float
        Start of the scored part, s from the first sample.
    progress : callable, optional
        ``progress(done, total)`` after each filter run.

    Returns
    -------
    list of BudgetRow
        The full scenario first, then one row per term.
    """
    from magheading.analysis.montecarlo import run_seed, varied_scenario
    from magheading.estimation.ekf import FilterConfig
    from magheading.scenario import load_scenario
    from magheading.trajectory import plan_duration_s

    if int(runs) < 1:
        raise ValueError(f"error_budget: runs must be >= 1, got {runs}")
    terms = [Term(t) for t in terms]
    cfg = config if config is not None else FilterConfig()
    base = load_scenario(scenario)
    master = int(base.seed if seed is None else seed)
    total_min = plan_duration_s(base.plan) / 60.0
    if minutes is not None:
        if not minutes > 0:
            raise ValueError(f"error_budget: minutes must be > 0, got {minutes}")
        total_min = min(total_min, float(minutes))
    if after_s >= 60.0 * total_min:
        raise ValueError(f"error_budget: after_s {after_s} s leaves nothing of a "
                         f"{60.0 * total_min:.0f} s flight to score")
    versions: list[Term | None] = [None, *terms]
    errs: dict[Term | None, list[np.ndarray]] = {v: [] for v in versions}
    sigs: dict[Term | None, list[np.ndarray]] = {v: [] for v in versions}
    done, total = 0, int(runs) * len(versions)
    for i in range(int(runs)):
        s = run_seed(master, i)
        varied = varied_scenario(base, s)
        for v in versions:
            scn = varied if v is None else without_term(varied, v)
            e, sg = _run(scn, s, total_min, cfg, after_s)
            errs[v].append(e)
            sigs[v].append(sg)
            done += 1
            if progress is not None:
                progress(done, total)
    rows = []
    rmse_all = None
    for v in versions:
        e = np.concatenate(errs[v])
        sg = np.concatenate(sigs[v])
        rmse = math.degrees(float(np.sqrt(np.mean(e**2))))
        if v is None:
            rmse_all = rmse
        share = None if v is None else math.sqrt(max(0.0, (rmse_all or 0.0) ** 2 - rmse**2))
        rows.append(BudgetRow(removed=v, rmse_deg=rmse,
                              mean_sigma_deg=math.degrees(float(np.mean(sg))),
                              mean_nees=float(np.mean((e / sg) ** 2)),
                              inside_2sigma=float(np.mean(np.abs(e) <= 2.0 * sg)),
                              share_deg=share, runs=int(runs)))
    return rows


def budget_markdown(rows: Sequence[BudgetRow], command: str) -> str:
    """The budget as a Markdown table (every number from ``command``)."""
    lines = [f"Command: `{command}`.", "",
             "| removed | heading RMSE | mean σ | NEES | inside 2σ | share (quadrature) |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        share = "—" if r.share_deg is None else f"{r.share_deg:.3f}°"
        lines.append(f"| {r.label} | {r.rmse_deg:.3f}° | {r.mean_sigma_deg:.3f}° | "
                     f"{r.mean_nees:.2f} | {100 * r.inside_2sigma:.0f} % | {share} |")
    return "\n".join(lines) + "\n"
