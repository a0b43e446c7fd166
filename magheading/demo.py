"""``make demo``: the paper's case end to end.

Simulates the bundled ``seed-paper`` scenario, runs the default (anchored) filter, the paper's
EKF and the two traditional baselines, computes the PCRB, prints a table and writes figures and
a Markdown report into the output folder.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", default="demo_output", help="output folder")
    parser.add_argument("--scenario", default="seed-paper")
    parser.add_argument("--minutes", type=float, default=None)
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .analysis.bounds import pcrb
    from .analysis.evaluate import evaluate
    from .deviation import deviation_coefficients, deviation_curve, exact_deviation
    from .estimation.api import EstimateOptions, EstimatorKind, estimate
    from .frames import wrap_angle
    from .record import write_record
    from .scenario import load_scenario, simulate_with_truth

    t0 = time.perf_counter()
    scn = load_scenario(args.scenario)
    record, truth = simulate_with_truth(scn, minutes=args.minutes)
    write_record(record, out / "flight.csv")
    print(f"simulated {scn.name}: {len(record)} samples, "
          f"{record.time_s[-1] / 60:.1f} min ({time.perf_counter() - t0:.1f} s)")

    results: dict[str, Any] = {}
    frames = {}
    bound = None
    for kind in (EstimatorKind.ANCHORED, EstimatorKind.EKF, EstimatorKind.SWING,
                 EstimatorKind.BATCH):
        t1 = time.perf_counter()
        est = estimate(record, EstimateOptions(kind=kind))
        if bound is None:
            bound = pcrb(record, est.inputs)
        frames[kind] = est.frame
        ev = evaluate(est.frame, record, pcrb_heading_rad=bound[:, 0])
        results[kind.value] = {**ev.as_dict(), "run_time_s": time.perf_counter() - t1}
        est.frame.to_csv(out / f"estimate_{kind.value}.csv", index=False, float_format="%.9g")
    if bound is None:
        raise RuntimeError("no estimator ran, so the PCRB was not computed")

    # true heading: the anchored filter without and with the anomaly map the flight flew over
    true_rows = {}
    grid = truth.anomaly_grid
    if grid is not None:
        from .field.anomaly import write_grid

        write_grid(grid, out / "anomaly_grid.nc")
    for label, anomaly in (("without map", None), ("with map", grid)):
        if label == "with map" and anomaly is None:
            continue
        est = estimate(record, EstimateOptions(kind=EstimatorKind.ANCHORED, anomaly=anomaly))
        ev = evaluate(est.frame, record)
        true_rows[label] = {
            "magnetic_rmse_deg": ev.heading_rmse_deg,
            "true_rmse_deg": ev.true_heading_rmse_deg,
            "true_mean_sigma_deg": ev.true_heading_mean_sigma_deg,
            "true_inside_2sigma": ev.true_heading_inside_2sigma,
            "declination_rmse_deg": ev.declination_rmse_deg,
        }
        if label == "with map":
            est.frame.to_csv(out / "estimate_anchored_map.csv", index=False, float_format="%.9g")
    results["true_heading"] = true_rows
    theader = (f"{'anchored':12s} {'magnetic °':>10s} {'true °':>8s} {'true σ °':>9s} "
               f"{'in 2σ':>6s} {'decl. error °':>13s}")
    tlines = [theader, "-" * len(theader)]
    for label, r in true_rows.items():
        tlines.append(f"{label:12s} {r['magnetic_rmse_deg']:10.4f} {r['true_rmse_deg']:8.4f} "
                      f"{r['true_mean_sigma_deg']:9.4f} {r['true_inside_2sigma']:6.2f} "
                      f"{r['declination_rmse_deg']:13.4f}")
    true_table = "\n".join(tlines)

    header = (f"{'estimator':10s} {'RMSE °':>8s} {'max °':>7s} {'σ °':>7s} {'in 2σ':>6s} "
              f"{'NEES':>7s} {'RMSE/PCRB':>9s} {'true-hdg RMSE °':>15s}")
    lines = [header, "-" * len(header)]
    for name, r in results.items():
        if name == "true_heading":
            continue
        lines.append(f"{name:10s} {r['heading_rmse_deg']:8.4f} {r['heading_max_error_deg']:7.3f} "
                     f"{r['heading_mean_sigma_deg']:7.4f} {r['inside_2sigma']:6.2f} "
                     f"{r['nees_heading']:7.2f} {r['rmse_over_pcrb']:9.2f} "
                     f"{r['true_heading_rmse_deg']:15.3f}")
    table = "\n".join(lines)
    print(f"\nmagnetic heading after the first 5 min (PCRB rms "
          f"{results['anchored']['pcrb_heading_rms_deg']:.4f}°):")
    print(table)
    print("\ntrue heading after the first 5 min (declination error: the declination used minus "
          "the true one, i.e. the field model's or the map's own error):")
    print(true_table)

    t = record.time_s / 60.0
    # 1. heading error with ±2σ (anchored and EKF)
    fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for ax, kind in zip(axes, (EstimatorKind.ANCHORED, EstimatorKind.EKF), strict=True):
        f = frames[kind]
        e = np.degrees(wrap_angle(np.radians(f["heading_mag_deg"] - record.column("true_heading_mag_deg"))))
        s = f["heading_mag_sigma_deg"].to_numpy()
        ax.plot(t, e, lw=0.8, label="error")
        ax.fill_between(t, -2 * s, 2 * s, alpha=0.3, label="±2σ (filter)")
        ax.plot(t, 2 * np.degrees(bound[:, 0]), "k--", lw=0.8, label="±2·PCRB")
        ax.plot(t, -2 * np.degrees(bound[:, 0]), "k--", lw=0.8)
        late = record.time_s >= 300.0
        lim = max(4 * float(np.median(s[late])), 1.2 * float(np.percentile(np.abs(e[late]), 99)))
        ax.set_ylim(-lim, lim)
        ax.set_ylabel("heading error, °")
        ax.set_title(f"{kind.value}: magnetic heading error")
        ax.legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("time, min")
    fig.tight_layout()
    fig.savefig(out / "heading_error.png", dpi=110)
    plt.close(fig)

    # 2. the paper's figure: errors of b and g with ±2σ
    fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    f = frames[EstimatorKind.ANCHORED]
    for ax, c in zip(axes, ("b", "g"), strict=True):
        e = f[c].to_numpy() - record.column(f"true_{c}")
        s = f[f"{c}_sigma"].to_numpy()
        ax.plot(t, e, lw=0.8, label=f"Δ{c}")
        ax.fill_between(t, -2 * s, 2 * s, alpha=0.3, label="±2σ")
        ax.set_ylim(-4 * np.nanmedian(s[len(s) // 2:]) - 1e-4, 4 * np.nanmedian(s[len(s) // 2:]) + 1e-4)
        ax.set_ylabel(f"Δ{c}")
        ax.legend(loc="upper right", fontsize=8)
    axes[0].set_title("errors of the induced coefficients b and g (anchored filter)")
    axes[-1].set_xlabel("time, min")
    fig.tight_layout()
    fig.savefig(out / "coefficients_b_g.png", dpi=110)
    plt.close(fig)

    # 3. trajectory coloured by the crustal anomaly along the track
    traj = truth.trajectory
    anom_total = np.einsum("ij,ij->i", truth.anomaly_ned_nT,
                           truth.main_ned_nT / np.linalg.norm(truth.main_ned_nT, axis=1)[:, None])
    fig, ax = plt.subplots(figsize=(6, 5))
    sc = ax.scatter(np.asarray(traj.east_m) / 1e3, np.asarray(traj.north_m) / 1e3, c=anom_total,
                    s=2, cmap="RdBu_r")
    fig.colorbar(sc, label="anomaly ΔT along track, nT")
    ax.set_xlabel("east, km")
    ax.set_ylabel("north, km")
    ax.set_aspect("equal")
    ax.set_title(f"{scn.name}: track over the anomaly field")
    fig.tight_layout()
    fig.savefig(out / "trajectory.png", dpi=110)
    plt.close(fig)

    # 4. deviation curve δ(ψ) of the carrier, level flight
    A0, p0 = record.true_coefficients()
    inc0 = np.radians(record.column("true_inclination_deg")[0])
    tot0 = record.column("true_field_nT")[0]
    psi = np.radians(np.arange(0, 361, 2.0))
    dc = deviation_coefficients(A0[0], p0[0], inc0, tot0)
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(np.degrees(psi), np.degrees(exact_deviation(A0[0], p0[0], inc0, tot0, psi)),
            label="exact (level compass)")
    ax.plot(np.degrees(psi), np.degrees(deviation_curve(dc, psi)), "--",
            label="A + B sinψ + C cosψ + D sin2ψ + E cos2ψ")
    ax.set_xlabel("magnetic heading, °")
    ax.set_ylabel("deviation δ, °")
    ax.legend(fontsize=8)
    ax.set_title("deviation of the carrier field")
    fig.tight_layout()
    fig.savefig(out / "deviation.png", dpi=110)
    plt.close(fig)

    (out / "summary.json").write_text(json.dumps(results, indent=2))
    (out / "report.md").write_text(
        f"# magheading demo: {scn.name}\n\n{record.time_s[-1] / 60:.1f} min, {len(record)} "
        f"samples.\n\n```\n{table}\n```\n\nTrue heading:\n\n```\n{true_table}\n```\n\n"
        "![heading](heading_error.png)\n\n"
        "![b and g](coefficients_b_g.png)\n\n![track](trajectory.png)\n\n"
        "![deviation](deviation.png)\n")
    print(f"\nfigures and report written to {out}/ (report.md, *.png, summary.json) in "
          f"{time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
