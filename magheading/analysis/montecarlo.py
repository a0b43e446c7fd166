"""Monte Carlo campaigns: independent seeded simulations of a scenario, each filtered.

Design
------
Run ``i`` of a campaign with master seed ``s`` uses child ``i`` of
``numpy.random.SeedSequence(s).spawn(runs)``, i.e. ``SeedSequence(s, spawn_key=(i,))``: the
simulation seed of the run is drawn from that child (:func:`run_seed`).  A run therefore depends
only on ``(s, i)`` — not on the number of runs, the engine, the worker it ran on or the runs
already finished — so identical seeds give identical results on every engine.

Truth
-----
By default (``CampaignSpec(truth="redraw")``) a campaign is a **Monte Carlo over the truth**:
every run redraws what a real fleet of flights would vary — the carrier coefficients from a
prior, the initial heading uniformly, the flight plan's speed, banks, amplitudes, durations and
start position (:class:`magheading.scenario.TruthVariation`, drawn from the run seed's
``trajectory`` stream by :func:`magheading.scenario.vary_scenario`; every run keeps the
scenario's duration), a new anomaly map (from the run seed), and of course new INS, fluxgate and
carrier-extra realisations.  ``truth="noise-only"`` is the former mode: one trajectory and
carrier, the crustal anomaly map drawn once from the master seed (the ``anomaly`` stream of
``SeedSequence(s)``, i.e. the map :func:`~magheading.scenario.simulate` draws for seed ``s``)
unless ``redraw_anomaly=True``; only the random parts of the sensors differ.  There each process
prepares the scenario once (:class:`magheading.scenario.Simulator`: trajectory, main field
along it, the fixed map and its samples) and then only draws the random parts per run.

``CampaignSpec(pcrb=True)`` also computes the PCRB along every run's own truth
(:func:`magheading.analysis.bounds.pcrb`, the generator's noise model), stored per run, so that
RMSE and bound can be pooled over runs (:func:`magheading.analysis.consistency.pcrb_check`).

Each run simulates the scenario, runs the heading filter and keeps, for the 15 core states, the
truth, the estimate, the estimation error (heading wrapped to ``(-π, π]``) and the filter's σ on a
time grid sub-sampled every ``store_every_s`` seconds, plus the NIS, the gating flags, the full
covariance at the last sample and a whiteness statistic of the full-rate NIS sequence.

Engines
-------
``Engine.LOCAL``
    This machine.  ``workers`` 1 (default): serial, in this process.  ``workers`` ≥ 2: a
    ``dask.distributed.LocalCluster`` of that many single-threaded worker processes (use
    ``workers=2`` on two cores).
``Engine.DASK``
    ``dask.distributed``: a ``LocalCluster(n_workers=workers)`` or an existing scheduler by
    address.  Results come back to this process, which writes them.

Incremental saving and resume
-----------------------------
Finished runs are written one small netCDF file per run into a campaign directory (by default
``RESULTS.nc.parts/`` next to the output) together with ``campaign.json`` describing the
campaign.  Rerunning the same campaign skips the runs already on disk; a directory made by a
different campaign (scenario, seed, filter, minutes, tuning) is refused.  The final file is
assembled from the parts (:func:`assemble`).

Dataset layout (:func:`run_campaign`)
-------------------------------------
dims ``run`` × ``time`` × ``state`` (+ ``state2`` for covariances, ``lag`` for whiteness).

=================  ========================  ============================================
variable           dims                      meaning (units of the state, see ``unit``)
=================  ========================  ============================================
``truth``          run, time, state          true value
``estimate``       run, time, state          filter estimate
``error``          run, time, state          estimate − truth (heading wrapped)
``sigma``          run, time, state          filter σ (square root of the diagonal)
``nis``            run, time                 normalized innovation squared (NaN if none)
``gated``          run, time                 measurement rejected
``warmup``         run, time                 inside the anchored filter's start window
``P_final``        run, state, state2        full covariance at the last sample
``final_error``    run, state                error at the last sample (full rate)
``nis_autocorr``   run, lag                  autocorrelation of the run's NIS sequence
``nis_count``      run                       samples used for ``nis_autocorr``
``run_seed``       run                       simulation seed of the run
``lat_deg`` …      time                      track of run 0 (``lat_deg``, ``lon_deg``,
                                             ``alt_m``, ``anomaly_total_nT``)
``initial_heading_deg`` run                  true heading at the first sample
``mag_delay_s``    run                       magnetometer delay of the run (generator)
``fluxgate_lag_s`` run                       fluxgate time constant of the run (generator)
``pcrb``           run, time, state          PCRB σ along the run's truth (``pcrb=True``)
=================  ========================  ============================================

Attributes: ``scenario``, ``scenario_source``, ``scenario_json``, ``seed``, ``filter``,
``minutes``, ``runs``, ``store_every_s``, ``filter_config`` (JSON), ``versions`` (JSON),
``created_utc``.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import enum
import hashlib
import json
import os
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np
import xarray as xr

__all__ = [
    "Engine",
    "CampaignSpec",
    "run_seed",
    "varied_scenario",
    "run_one",
    "campaign_simulator",
    "run_campaign",
    "assemble",
    "parts_dir_for",
    "load_results",
    "package_versions",
    "NETCDF_ENGINE",
]

#: netCDF engine used for every file written here.
NETCDF_ENGINE: Final = "h5netcdf"
#: Lags of the NIS autocorrelation (samples at the full rate).
WHITENESS_LAGS: tuple[int, ...] = (1, 2, 5, 10, 20, 50)

ProgressCallback = Callable[[int, int], None]

#: Campaign truth modes (:class:`CampaignSpec`).
TRUTH_MODES: tuple[str, ...] = ("redraw", "noise-only")


class Engine(enum.StrEnum):
    """Where the runs are computed."""

    LOCAL = "local"
    DASK = "dask"


@dataclass(frozen=True)
class CampaignSpec:
    """What a campaign computes (everything a run depends on).

    Parameters
    ----------
    scenario : str
        Bundled scenario name or TOML path.
    runs : int
        Number of runs (≥ 1).
    seed : int, optional
        Master seed; defaults to the scenario's own seed.
    filter : str
        ``"anchored"`` (default) or ``"ekf"`` (the paper's EKF).
    minutes : float, optional
        Keep only the first minutes of the flight.
    store_every_s : float
        Spacing of the stored time grid, s (the filter runs at the full rate).  ``0`` keeps every
        sample.
    config : FilterConfig, optional
        Filter tuning (its ``kind`` is overridden by ``filter``).
    redraw_anomaly : bool
        ``truth="noise-only"`` only: ``False`` (default) one anomaly map for the whole
        campaign, drawn from the master seed; ``True`` every run draws its own map.
    truth : str
        ``"redraw"`` (default): Monte Carlo over the truth (module docstring);
        ``"noise-only"``: one truth, new noise per run.
    variation : TruthVariation, optional
        How ``truth="redraw"`` varies the truth (default ``TruthVariation()``).
    pcrb : bool
        Also compute the PCRB along each run's truth (≈ 3–6 s per 30 min run).
    """

    scenario: str
    runs: int
    seed: int | None = None
    filter: str = "anchored"
    minutes: float | None = None
    store_every_s: float = 1.0
    config: Any = None
    redraw_anomaly: bool = False
    truth: str = "redraw"
    variation: Any = None
    pcrb: bool = False

    def __post_init__(self) -> None:
        if self.truth not in TRUTH_MODES:
            raise ValueError(f"CampaignSpec.truth must be one of {', '.join(TRUTH_MODES)}, "
                             f"got {self.truth!r}")
        if self.variation is not None and self.truth != "redraw":
            raise ValueError("CampaignSpec.variation applies only to truth='redraw'")
        if int(self.runs) < 1:
            raise ValueError(f"CampaignSpec.runs must be >= 1, got {self.runs}")
        if self.filter not in ("anchored", "ekf"):
            raise ValueError(
                f"CampaignSpec.filter must be 'anchored' or 'ekf', got {self.filter!r}")
        if self.minutes is not None and not self.minutes > 0:
            raise ValueError(f"CampaignSpec.minutes must be > 0, got {self.minutes}")
        if self.store_every_s < 0:
            raise ValueError(f"CampaignSpec.store_every_s must be >= 0, got {self.store_every_s}")

    def filter_config(self) -> Any:
        """The :class:`~magheading.estimation.ekf.FilterConfig` used by every run."""
        from magheading.estimation.ekf import FilterConfig, FilterKind

        cfg = self.config if self.config is not None else FilterConfig()
        kind = FilterKind.ANCHORED if self.filter == "anchored" else FilterKind.EKF
        return dataclasses.replace(cfg, kind=kind)

    def master_seed(self) -> int:
        """The master seed (the scenario's when none was given)."""
        if self.seed is not None:
            return int(self.seed)
        from magheading.scenario import load_scenario

        return int(load_scenario(self.scenario).seed)

    def resolved(self) -> CampaignSpec:
        """Copy with the master seed filled in (so workers need not load the scenario for it)."""
        return dataclasses.replace(self, seed=self.master_seed())

    def identity(self) -> dict[str, Any]:
        """JSON-able description used to recognise the same campaign on resume."""
        cfg = self.filter_config()
        cfg_d = {k: (v.value if isinstance(v, enum.Enum) else v)
                 for k, v in dataclasses.asdict(cfg).items()}
        return {
            "scenario": str(self.scenario),
            "seed": self.master_seed(),
            "filter": self.filter,
            "minutes": self.minutes,
            "store_every_s": float(self.store_every_s),
            "filter_config": cfg_d,
            "redraw_anomaly": bool(self.redraw_anomaly),
            "truth": self.truth,
            "variation": (None if self.truth != "redraw"
                          else dataclasses.asdict(self.truth_variation())),
            "pcrb": bool(self.pcrb),
        }

    def truth_variation(self) -> Any:
        """The :class:`~magheading.scenario.TruthVariation` of a ``truth="redraw"`` campaign."""
        from magheading.scenario import TruthVariation

        return self.variation if self.variation is not None else TruthVariation()


def run_seed(master_seed: int, index: int) -> int:
    """Simulation seed of run ``index``: drawn from child ``index`` of the master sequence.

    ``SeedSequence(master_seed, spawn_key=(index,))`` is exactly the ``index``-th element of
    ``SeedSequence(master_seed).spawn(runs)`` for any ``runs > index``.
    """
    if index < 0:
        raise ValueError(f"run index must be >= 0, got {index}")
    child = np.random.SeedSequence(int(master_seed), spawn_key=(int(index),))
    return int(child.generate_state(1, np.uint64)[0] >> np.uint64(1))


def package_versions() -> dict[str, str]:
    """Versions of the package and of the libraries that shape the numbers."""
    import importlib.metadata as md

    import magheading

    out = {"magheading": magheading.__version__}
    for pkg in ("numpy", "scipy", "numba", "xarray", "pandas", "dask", "distributed",
                "wmm-calculator", "ppigrf", "harmonica", "h5netcdf", "matplotlib"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            pass
    return out


def _autocorr(seq: np.ndarray, lags: Sequence[int]) -> np.ndarray:
    y = seq - seq.mean()
    den = float(y @ y)
    out = np.full(len(lags), np.nan)
    if den <= 0:
        return out
    for j, lag in enumerate(lags):
        if lag < y.size:
            out[j] = float(y[lag:] @ y[:-lag]) / den
    return out


def _truth_matrix(record: Any) -> np.ndarray:
    from magheading.frames import wrap_angle
    from magheading.record import COEFF_NAMES

    cols = [wrap_angle(np.radians(record.column("true_heading_mag_deg"))),
            np.radians(record.column("true_inclination_deg")),
            record.column("true_field_nT")]
    cols += [record.column(f"true_{c}") for c in COEFF_NAMES]
    cols += [record.column(f"true_{c}_nT") for c in ("P", "Q", "R")]
    return np.column_stack(cols)


def _stored_indices(time_s: np.ndarray, every_s: float) -> np.ndarray:
    if every_s <= 0 or time_s.size < 2:
        return np.arange(time_s.size)
    rel = time_s - time_s[0]
    grid = np.arange(0.0, rel[-1] + 1e-9, every_s)
    idx = np.searchsorted(rel, grid - 1e-9, side="left")
    idx = np.unique(np.clip(idx, 0, time_s.size - 1))
    if idx[-1] != time_s.size - 1:
        idx = np.r_[idx, time_s.size - 1]
    return idx


_SIMULATORS: dict[tuple[Any, ...], Any] = {}


def campaign_simulator(spec: CampaignSpec) -> Any:
    """The :class:`~magheading.scenario.Simulator` of a campaign, prepared once per process.

    The fixed anomaly map (unless ``spec.redraw_anomaly``) comes from the master seed.
    """
    from magheading.scenario import Simulator

    anomaly_seed = None if spec.redraw_anomaly else spec.master_seed()
    key = (str(spec.scenario), spec.minutes, anomaly_seed)
    sim = _SIMULATORS.get(key)
    if sim is None:
        if len(_SIMULATORS) >= 2:
            _SIMULATORS.pop(next(iter(_SIMULATORS)))
        sim = Simulator(spec.scenario, minutes=spec.minutes, anomaly_seed=anomaly_seed)
        _SIMULATORS[key] = sim
    return sim


_PRIORS: dict[tuple[Any, ...], tuple[np.ndarray, Any]] = {}


def _cached_prior(spec: CampaignSpec, record: Any) -> Any:
    """Field-model prior along the campaign's track, computed once per process.

    Reused only when the run's track equals the cached one exactly (positions and time stamps).
    """
    from magheading.estimation.inputs import prepare_inputs

    key = (str(spec.scenario), spec.minutes)
    track = record.data[["lat_deg", "lon_deg", "alt_m", "time_s"]].to_numpy(float)
    hit = _PRIORS.get(key)
    if hit is not None and hit[0].shape == track.shape and np.array_equal(hit[0], track):
        return hit[1]
    prior = prepare_inputs(record).prior
    _PRIORS.clear()
    _PRIORS[key] = (track, prior)
    return prior


_SCENARIOS: dict[str, Any] = {}


def varied_scenario(scenario: Any, seed: int, variation: Any = None) -> Any:
    """The truth of the run with simulation seed ``seed``: ``scenario`` varied by
    :func:`~magheading.scenario.vary_scenario` with the seed's ``trajectory`` stream."""
    from magheading.scenario import stream, vary_scenario

    return vary_scenario(scenario, stream(seed, "trajectory"), variation)


def simulate_run(spec: CampaignSpec, seed: int) -> tuple[Any, Any]:
    """Record and truth of one run with simulation seed ``seed`` (module docstring, Truth).

    ``truth="noise-only"``: the campaign's prepared simulator.  ``truth="redraw"``: the
    scenario varied by :func:`~magheading.scenario.vary_scenario` with the seed's
    ``trajectory`` stream, simulated (new map included) with the seed, cut to the scenario's
    duration (or ``minutes``).
    """
    from magheading.scenario import Simulator, load_scenario
    from magheading.trajectory import plan_duration_s

    if spec.truth == "noise-only":
        return campaign_simulator(spec).simulate_with_truth(seed)
    key = str(spec.scenario)
    scn = _SCENARIOS.get(key)
    if scn is None:
        scn = _SCENARIOS[key] = load_scenario(spec.scenario)
    varied = varied_scenario(scn, seed, spec.truth_variation())
    minutes = plan_duration_s(scn.plan) / 60.0
    if spec.minutes is not None:
        minutes = min(minutes, float(spec.minutes))
    return Simulator(varied, minutes=minutes).simulate_with_truth(seed)


def run_one(spec: CampaignSpec, index: int) -> xr.Dataset:
    """Simulate and filter run ``index`` of a campaign.

    Parameters
    ----------
    spec : CampaignSpec
    index : int
        Run number, ``0 <= index < spec.runs``.

    Returns
    -------
    xarray.Dataset
        The run's variables (module docstring) without the ``run`` dimension; attribute
        ``run`` = ``index``.
    """
    from magheading.estimation.ekf import run_filter
    from magheading.estimation.inputs import prepare_inputs
    from magheading.estimation.layout import CORE_LABELS, CORE_UNITS, HEADING, N_CORE
    from magheading.frames import wrap_angle

    if not 0 <= index < spec.runs:
        raise ValueError(f"run index {index} outside 0..{spec.runs - 1}")
    seed = run_seed(spec.master_seed(), index)
    record, sim = simulate_run(spec, seed)
    cfg = spec.filter_config()
    inputs = prepare_inputs(record, prior=_cached_prior(spec, record))
    res = run_filter(inputs, cfg)
    truth = _truth_matrix(record)
    est = res.x[:, :N_CORE]
    sig = res.sigma[:, :N_CORE]
    err = est - truth
    err[:, HEADING] = wrap_angle(err[:, HEADING])
    t = record.time_s
    idx = _stored_indices(t, spec.store_every_s)

    nis = np.asarray(res.nis, float)
    ok = np.isfinite(nis) & ~np.asarray(res.gated, bool) & ~np.asarray(res.warmup, bool)
    nis_used = nis[ok]
    ac = _autocorr(nis_used, WHITENESS_LAGS) if nis_used.size > 2 else np.full(
        len(WHITENESS_LAGS), np.nan)

    main = sim.main_ned_nT
    unit_main = main / np.linalg.norm(main, axis=1, keepdims=True)
    anomaly_total = np.einsum("ij,ij->i", sim.anomaly_ned_nT, unit_main)

    st = list(CORE_LABELS)
    P = np.asarray(res.final_state.P, float)[:N_CORE, :N_CORE]
    gen = record.meta.get("generator", {})
    extra: dict[str, Any] = {
        "initial_heading_deg": ((), float(record.column("true_heading_deg")[0])),
        "mag_delay_s": ((), float(gen.get("fluxgate", {}).get("delay_s", np.nan))),
        "fluxgate_lag_s": ((), float(gen.get("fluxgate", {}).get("lag_tau_s", np.nan))),
    }
    if spec.pcrb:
        from magheading.analysis.bounds import pcrb as _pcrb

        bound = np.asarray(_pcrb(record, inputs, cfg), float)[:, :N_CORE]
        extra["pcrb"] = (("time", "state"), bound[idx])
    ds = xr.Dataset(
        {
            **extra,
            "truth": (("time", "state"), truth[idx]),
            "estimate": (("time", "state"), est[idx]),
            "error": (("time", "state"), err[idx]),
            "sigma": (("time", "state"), sig[idx]),
            "nis": (("time",), nis[idx]),
            "gated": (("time",), np.asarray(res.gated, bool)[idx].astype(np.int8)),
            "warmup": (("time",), np.asarray(res.warmup, bool)[idx].astype(np.int8)),
            "P_final": (("state", "state2"), P),
            "final_error": (("state",), err[-1]),
            "nis_autocorr": (("lag",), ac),
            "nis_count": ((), np.int64(nis_used.size)),
            "run_seed": ((), np.int64(seed)),
            "lat_deg": (("time",), record.column("lat_deg")[idx]),
            "lon_deg": (("time",), record.column("lon_deg")[idx]),
            "alt_m": (("time",), record.column("alt_m")[idx]),
            "anomaly_total_nT": (("time",), anomaly_total[idx]),
        },
        coords={
            "time": ("time", t[idx], {"units": "s"}),
            "state": ("state", st),
            "state2": ("state2", st),
            "unit": ("state", list(CORE_UNITS)),
            "lag": ("lag", np.asarray(WHITENESS_LAGS, np.int64)),
        },
        attrs={"run": int(index), "samples": int(t.size),
               "gated_samples": int(np.asarray(res.gated, bool).sum()),
               "change_event_times_s": json.dumps(record.meta.get("change_event_times_s", []))},
    )
    return ds


# ----------------------------------------------------------------------------- campaign store
def parts_dir_for(output: str | Path) -> Path:
    """Default campaign directory of an output file: ``<output>.parts``."""
    out = Path(output)
    return out.with_name(out.name + ".parts")


def _part_path(parts: Path, index: int) -> Path:
    return parts / f"run_{index:06d}.nc"


def _write_atomic(ds: xr.Dataset, path: Path) -> None:
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    ds.to_netcdf(tmp, engine=NETCDF_ENGINE)
    os.replace(tmp, path)


def _identity_hash(identity: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()[:16]


def _prepare_parts(spec: CampaignSpec, parts: Path) -> None:
    parts.mkdir(parents=True, exist_ok=True)
    ident = spec.identity()
    meta_path = parts / "campaign.json"
    if meta_path.exists():
        old = json.loads(meta_path.read_text())
        if old.get("identity_hash") != _identity_hash(ident):
            raise ValueError(
                f"{parts} belongs to another campaign ({old.get('identity', {})}); use a new "
                f"output name or remove that directory")
    else:
        meta_path.write_text(json.dumps({"identity": ident, "identity_hash": _identity_hash(ident)},
                                        indent=1, default=str))


def finished_runs(parts: str | Path, runs: int) -> list[int]:
    """Indices ``< runs`` already saved in a campaign directory."""
    p = Path(parts)
    return [i for i in range(runs) if _part_path(p, i).exists()]


def _dask_results(spec: CampaignSpec, todo: list[int], workers: int | None,
                  scheduler: str | None) -> Iterable[tuple[int, xr.Dataset]]:
    from distributed import Client, LocalCluster, as_completed

    cluster = None
    if scheduler:
        client = Client(scheduler)
    else:
        cluster = LocalCluster(n_workers=workers or 2, threads_per_worker=1, processes=True,
                               dashboard_address=None)
        client = Client(cluster)
    try:
        futures = client.map(run_one, [spec] * len(todo), todo, pure=False)
        index_of = {f.key: i for f, i in zip(futures, todo, strict=True)}
        for fut in as_completed(futures):
            ds = fut.result()
            yield index_of[fut.key], ds
            fut.release()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def run_campaign(
    spec: CampaignSpec,
    output: str | Path | None = None,
    *,
    engine: Engine | str = Engine.LOCAL,
    workers: int | None = None,
    scheduler: str | None = None,
    parts_dir: str | Path | None = None,
    progress: ProgressCallback | None = None,
    pcrb: bool = False,
) -> xr.Dataset:
    """Run (or resume) a Monte Carlo campaign and assemble its results.

    Parameters
    ----------
    spec : CampaignSpec
    output : path, optional
        Final netCDF file (h5netcdf engine).  Without it and without ``parts_dir`` nothing is
        saved and nothing resumes.
    engine : Engine or str
        ``local`` (this machine) or ``dask``.
    workers : int, optional
        ``local``: 1 (default) runs serially in this process, ≥ 2 on a ``LocalCluster`` of that
        many workers.  ``dask``: workers of the ``LocalCluster`` (default 2).
    scheduler : str, optional
        Address of an existing Dask scheduler (implies ``engine="dask"``).
    parts_dir : path, optional
        Campaign directory for the per-run files (default ``<output>.parts``).
    progress : callable(done, total), optional
        Called after each finished run (and once at the start with the runs found on disk).
    pcrb : bool
        Also compute the PCRB along every run's truth (the same as ``spec.pcrb``), stored as
        ``pcrb`` (run, time, state).

    Returns
    -------
    xarray.Dataset
        See the module docstring.
    """
    engine = Engine(engine)
    if scheduler:
        engine = Engine.DASK
    spec = spec.resolved()
    if pcrb and not spec.pcrb:
        spec = dataclasses.replace(spec, pcrb=True)
    parts: Path | None = None
    if parts_dir is not None:
        parts = Path(parts_dir)
    elif output is not None:
        parts = parts_dir_for(output)
    results: dict[int, xr.Dataset] = {}
    done: list[int] = []
    if parts is not None:
        _prepare_parts(spec, parts)
        done = finished_runs(parts, spec.runs)
    todo = [i for i in range(spec.runs) if i not in set(done)]
    total = spec.runs
    count = len(done)
    if progress is not None:
        progress(count, total)

    def _keep(i: int, ds: xr.Dataset) -> None:
        nonlocal count
        if parts is not None:
            _write_atomic(ds, _part_path(parts, i))
        else:
            results[i] = ds
        count += 1
        if progress is not None:
            progress(count, total)

    if todo:
        if engine is Engine.LOCAL and (workers is None or int(workers) <= 1):
            for i in todo:
                _keep(i, run_one(spec, i))
        else:
            for i, ds in _dask_results(spec, todo, workers, scheduler):
                _keep(i, ds)

    if parts is not None:
        ds = assemble(parts, spec)
    else:
        ds = _stack([results[i] for i in range(spec.runs)], spec)
    if output is not None:
        out = Path(output)
        out.parent.mkdir(parents=True, exist_ok=True)
        _write_atomic(ds, out)
    return ds


def _stack(per_run: list[xr.Dataset], spec: CampaignSpec) -> xr.Dataset:
    from magheading.scenario import load_scenario

    t0 = per_run[0]["time"].values
    for k, d in enumerate(per_run):
        if d.sizes["time"] != t0.size or not np.array_equal(d["time"].values, t0):
            raise ValueError(f"run {d.attrs.get('run', k)} has another time grid than run 0")
    track = ["lat_deg", "lon_deg", "alt_m", "anomaly_total_nT"]
    first = per_run[0]
    body = [d.drop_vars(track) for d in per_run]
    ds = xr.concat(body, dim="run", coords="minimal", compat="override", join="override",
                   combine_attrs="drop")
    ds = ds.assign_coords(run=("run", np.array([d.attrs["run"] for d in per_run], np.int64)))
    for v in track:
        ds[v] = first[v]
    ds["gated_samples"] = ("run", np.array([d.attrs["gated_samples"] for d in per_run], np.int64))
    if "pcrb" in ds:
        ds["pcrb"].attrs["description"] = "posterior Cramér–Rao σ bound along each run's truth"
    scn = load_scenario(spec.scenario)
    ident = spec.identity()
    ds.attrs = {
        "title": f"magheading Monte Carlo campaign: {scn.name}",
        "scenario": scn.name,
        "scenario_source": str(spec.scenario),
        "scenario_description": scn.description,
        "scenario_json": scn.spec.model_dump_json(),
        "seed": int(spec.master_seed()),
        "filter": spec.filter,
        "minutes": float(spec.minutes) if spec.minutes is not None else float("nan"),
        "runs": int(len(per_run)),
        "samples_per_run": int(first.attrs["samples"]),
        "store_every_s": float(spec.store_every_s),
        "truth": spec.truth,
        "truth_variation": json.dumps(ident["variation"]),
        "anomaly_map": ("drawn per run from the run seed"
                        if spec.redraw_anomaly or spec.truth == "redraw"
                        else "one map for the campaign, from the master seed"),
        "filter_config": json.dumps(ident["filter_config"], default=str),
        "change_event_times_s": first.attrs.get("change_event_times_s", "[]"),
        "versions": json.dumps(package_versions()),
        "created_utc": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
    }
    return ds


def assemble(parts: str | Path, spec: CampaignSpec) -> xr.Dataset:
    """Assemble the final dataset from a campaign directory (all ``spec.runs`` runs needed)."""
    p = Path(parts)
    missing = [i for i in range(spec.runs) if not _part_path(p, i).exists()]
    if missing:
        raise ValueError(f"{p}: {len(missing)} run(s) not finished yet (first {missing[:5]})")
    per_run = []
    for i in range(spec.runs):
        with xr.open_dataset(_part_path(p, i), engine=NETCDF_ENGINE) as d:
            per_run.append(d.load())
    return _stack(per_run, spec)


def load_results(path: str | Path) -> xr.Dataset:
    """Open a campaign file written by :func:`run_campaign` (loaded into memory)."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"campaign results '{p}' not found")
    with xr.open_dataset(p, engine=NETCDF_ENGINE) as d:
        ds = d.load()
    for v in ("error", "sigma", "nis"):
        if v not in ds:
            raise ValueError(f"{p}: not a magheading campaign file (no variable '{v}')")
    return ds
