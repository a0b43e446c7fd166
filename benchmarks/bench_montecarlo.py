"""Benchmark of Monte Carlo campaigns (not a test).

Runs a short campaign (default 20 runs × 30 min of seed-paper at 10 Hz), measures runs/s and
extrapolates to the acceptance campaign of issue 5 (1000 runs × 30 min ≤ 10 min).  Prints one JSON
line.  Example::

    .venv/bin/python benchmarks/bench_montecarlo.py --runs 20 --filter ekf --engine local
    .venv/bin/python benchmarks/bench_montecarlo.py --runs 20 --engine local --workers 1
    .venv/bin/python benchmarks/bench_montecarlo.py --runs 20 --engine dask --workers 2

The local engine uses ``--workers`` (default 2: a LocalCluster on both cores; 1: serial).  The
campaign flies one anomaly map (the default); ``--redraw-anomaly`` draws one per run.  The
wall time includes starting the cluster and each worker's one-off preparation of the scenario.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time


def main() -> None:
    from magheading.analysis.montecarlo import CampaignSpec, run_campaign, run_one

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scenario", default="seed-paper")
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--filter", default="anchored", choices=["anchored", "ekf"])
    ap.add_argument("--engine", default="local", choices=["local", "dask"])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--target-runs", type=int, default=1000)
    ap.add_argument("--redraw-anomaly", action="store_true")
    args = ap.parse_args()

    spec = CampaignSpec(args.scenario, runs=args.runs, minutes=args.minutes, filter=args.filter,
                        seed=12345, redraw_anomaly=args.redraw_anomaly).resolved()
    t0 = time.perf_counter()
    run_one(spec, 0)  # warm-up: numba compilation / cache load and scenario parsing
    warm = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:
        t1 = time.perf_counter()
        run_campaign(spec, os.path.join(tmp, "bench.nc"), engine=args.engine,
                     workers=args.workers)
        wall = time.perf_counter() - t1
    rate = args.runs / wall
    print(json.dumps({
        "scenario": args.scenario, "filter": args.filter, "engine": args.engine,
        "workers": args.workers, "runs": args.runs, "redraw_anomaly": args.redraw_anomaly,
        "minutes": args.minutes, "warmup_s": round(warm, 2), "wall_s": round(wall, 2),
        "runs_per_s": round(rate, 4),
        f"extrapolated_{args.target_runs}_runs_min": round(args.target_runs / rate / 60.0, 1),
        "target_min": 10.0, "cpus": os.cpu_count(),
    }))


if __name__ == "__main__":
    main()
