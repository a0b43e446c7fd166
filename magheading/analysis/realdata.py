"""The real-data suite: the default estimator on the undisturbed BROAD trials, scored honestly.

BROAD (Laidig et al., *Data* 6(7), 2021, CC BY 4.0) is a MEMS IMU (magnetometer, gyroscope)
moved by hand in a laboratory with an optical motion-capture reference.  The trials here are
the undisturbed ones (01, 03, 05, 07, 10, 15).  Rules of the suite (issue "Real flights"):

* **Input as an INS user has it**: the reader's gyro heading increments (tilt-aided strapdown,
  :mod:`magheading.io.broad`), the optical pitch and roll as the attitude reference; the
  optical yaw is used **only for scoring**.
* **One constant offset**: the optical frame's north is not magnetic north, so the error is the
  estimate minus the optical yaw minus one constant (the circular mean of the difference over
  the scored rows).
* **One set of defaults for every trial**: :class:`~magheading.estimation.api.EstimateOptions`
  with the laboratory site only (no per-trial tuning); the robust pipeline that
  ``magheading estimate`` runs.
* Scored rows: finite estimate and reference with ``|pitch|`` and ``|roll|`` below 45° (near
  gimbal lock the Euler heading is ill-defined).

Per trial: the measurement-update rate (the 30-Hz default limit of
``FilterConfig.max_update_rate_hz`` runs the full 285.7 Hz on block means of 10 samples), heading
RMS and standard deviation of the error, share of errors inside 2σ, mean NIS
of the taken updates, share of usable measurements gated, estimated magnetometer delay (when
the estimator reports one), health verdict, wall time and the real-time factor.
``python -m magheading.analysis.realdata`` (``make realdata``) writes ``docs/realdata.md`` and a
JSON beside it; ``--filter-option KEY=VALUE`` (repeatable, as for ``magheading montecarlo``)
scores a non-default tuning, e.g. ``yaw_rate_scale=true``, with the tables saying so.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["UNDISTURBED", "TrialScore", "score_frame", "run_trial", "run_suite",
           "suite_markdown", "main"]

#: The undisturbed BROAD trials of the suite (file name prefixes).
UNDISTURBED: tuple[str, ...] = ("01", "03", "05", "07", "10", "15")
MAX_TILT_DEG = 45.0


@dataclass(frozen=True)
class TrialScore:
    """Score of one trial (degrees, seconds; NaN-free: missing values are None)."""

    trial: str
    file: str
    samples: int
    rate_hz: float
    duration_s: float
    scored_rows: int
    heading_rms_deg: float
    heading_std_deg: float
    inside_2sigma: float
    median_sigma_deg: float
    mean_nis: float | None
    gated_share: float
    delay_s: float | None
    health_verdict: str
    restarts: int
    wall_s: float
    update_rate_hz: float | None = None  # measurement updates (FilterConfig.max_update_rate_hz)
    inside_2sigma_settled_offset: float | None = None  # offset fitted after the start window
    rest_minus_motion_deg: float | None = None  # mean error at rest − in motion, after the window

    @property
    def realtime_factor(self) -> float:
        return self.duration_s / self.wall_s if self.wall_s > 0 else math.inf


def score_frame(frame: Any, ref_heading_deg: np.ndarray, pitch_deg: np.ndarray,
                roll_deg: np.ndarray, moving: np.ndarray | None = None) -> dict[str, Any]:
    """Heading error statistics of an estimate table against a reference with one offset.

    Returns ``rms_deg``, ``std_deg``, ``inside_2sigma``, ``median_sigma_deg``, ``offset_deg``
    and ``rows`` over the rows with finite values and ``|pitch|, |roll| < 45°``, and
    ``inside_2sigma_settled_offset``: the same rows with the offset fitted on those of them
    after the start window (the frame's ``warmup`` column; all rows without it).

    With ``moving`` (N,) bool (BROAD's ``movement`` flag), ``rest_minus_motion_deg`` is the
    mean error of the scored rows after the start window at rest minus that of those in
    motion (one offset cancels in the difference; None when either set is empty or without
    ``moving``): a heading that sits elsewhere at rest than in motion shows there.
    """
    h = frame["heading_mag_deg"].to_numpy(float)
    s = frame["heading_mag_sigma_deg"].to_numpy(float)
    d = np.radians(h - np.asarray(ref_heading_deg, float))
    ok = (np.isfinite(d) & np.isfinite(s) & (np.abs(pitch_deg) < MAX_TILT_DEG)
          & (np.abs(roll_deg) < MAX_TILT_DEG))
    if not ok.any():
        raise ValueError("no row with a finite estimate and reference below 45° of tilt")
    off = float(np.angle(np.mean(np.exp(1j * d[ok]))))
    e = np.degrees(np.angle(np.exp(1j * (d[ok] - off))))
    # the same rows scored with the offset fitted on the rows after the start window only
    # (the converging rows, σ of degrees, otherwise weigh a third of the plain mean)
    warm = (frame["warmup"].to_numpy(bool) if "warmup" in frame
            else np.zeros(len(d), bool))
    late = ok & ~warm
    off_late = float(np.angle(np.mean(np.exp(1j * d[late])))) if late.any() else off
    e_late = np.degrees(np.angle(np.exp(1j * (d[ok] - off_late))))
    rest_minus_motion = None
    if moving is not None:
        mv = np.asarray(moving, bool)[ok]
        after = ~warm[ok]
        if (after & mv).any() and (after & ~mv).any():
            rest_minus_motion = float(np.mean(e[after & ~mv]) - np.mean(e[after & mv]))
    return {"rms_deg": float(np.sqrt(np.mean(e**2))), "std_deg": float(np.std(e)),
            "inside_2sigma": float(np.mean(np.abs(e) <= 2.0 * s[ok])),
            "inside_2sigma_settled_offset": float(np.mean(np.abs(e_late) <= 2.0 * s[ok])),
            "median_sigma_deg": float(np.median(s[ok])), "offset_deg": math.degrees(off),
            "rows": int(ok.sum()), "rest_minus_motion_deg": rest_minus_motion}


def run_trial(path: str | Path, downsample_hz: float | None = None,
              options: Any = None) -> TrialScore:
    """Read one BROAD trial, run the robust pipeline with the suite's defaults, score it."""
    from ..estimation.api import EstimateOptions
    from ..io import read_log
    from ..pipeline import estimate_robust
    from .broad_changes import BROAD_SITE

    p = Path(path)
    rec = read_log(p, downsample_hz=downsample_hz) if downsample_hz else read_log(p)
    opt = options or EstimateOptions(site=BROAD_SITE)
    t0 = time.perf_counter()
    res = estimate_robust(rec, opt)
    wall = time.perf_counter() - t0
    moving = rec.column("movement") > 0.5 if "movement" in rec.data else None
    sc = score_frame(res.frame, rec.column("ref_heading_deg"), rec.column("pitch_deg"),
                     rec.column("roll_deg"), moving)
    t = rec.time_s
    dur = float(t[-1] - t[0])
    return TrialScore(
        trial=p.name[:2], file=p.name, samples=len(rec), rate_hz=(len(rec) - 1) / dur,
        duration_s=dur, scored_rows=int(sc["rows"]), heading_rms_deg=sc["rms_deg"],
        heading_std_deg=sc["std_deg"], inside_2sigma=sc["inside_2sigma"],
        median_sigma_deg=sc["median_sigma_deg"], mean_nis=res.summary.get("mean_nis"),
        gated_share=float(res.summary["gated_share"]), delay_s=res.summary.get("delay_s"),
        health_verdict=str(res.summary.get("health_verdict")),
        restarts=len(res.report.restarts), wall_s=wall,
        update_rate_hz=res.summary.get("update_rate_hz"),
        inside_2sigma_settled_offset=sc["inside_2sigma_settled_offset"],
        rest_minus_motion_deg=sc["rest_minus_motion_deg"])


def run_suite(data_dir: str | Path, downsample_hz: float | None = None,
              trials: tuple[str, ...] = UNDISTURBED,
              progress: Callable[[str], None] | None = None,
              options: Any = None) -> list[TrialScore]:
    """Score every trial of ``trials`` found in ``data_dir`` (missing ones are skipped);
    ``options``: :class:`~magheading.estimation.api.EstimateOptions` (default: the suite's)."""
    d = Path(data_dir)
    out = []
    for tr in trials:
        files = sorted(d.glob(f"{tr}_undisturbed_*"))
        if not files:
            continue
        score = run_trial(files[0], downsample_hz, options)
        out.append(score)
        if progress is not None:
            progress(f"{tr}: heading RMS {score.heading_rms_deg:.2f}°, "
                     f"{100 * score.inside_2sigma:.0f} % inside 2σ, "
                     f"gated {100 * score.gated_share:.0f} %, {score.wall_s:.1f} s")
    return out


def _fmt(v: float | None, spec: str) -> str:
    return "–" if v is None or not np.isfinite(v) else format(v, spec)


def suite_markdown(runs: dict[str, list[TrialScore]], command: str) -> str:
    """The ``docs/realdata.md`` text: one table per input rate (every number from ``command``)."""
    lines = [
        "# Real data: undisturbed BROAD trials",
        "",
        "Generated by `" + command + "` (do not edit by hand; `make realdata` rewrites it).",
        "",
        "Default options of `magheading estimate` (robust pipeline, anchored filter, adaptive",
        "magnetometer noise) with the laboratory site only; gyro heading increments as input;",
        "the optical yaw only for scoring, with one constant offset per trial; rows with",
        "|pitch| and |roll| < 45°.  BROAD: Laidig et al., Data 6(7), 2021 (CC BY 4.0).",
        "The offset is the circular mean of the error over the scored rows; \"settled offset\"",
        "scores the same rows with the offset fitted on the rows after the start window only",
        "(the converging rows otherwise make up a third of that mean and set it).",
        "\"rest − motion\": the mean error after the start window at rest minus that in",
        "motion (BROAD's `movement` flag); the one offset cancels in it.",
        "σ includes that of a local turn of magnetic north where the compensated field's",
        "modulus departs from its running mean (`health.local_field_sigma_deg`).",
    ]
    for title, scores in runs.items():
        lines += _table(title, scores)
    return "\n".join(lines) + "\n"


def _percent(share: float | None) -> float | None:
    return None if share is None else 100.0 * share


def _table(title: str, scores: list[TrialScore]) -> list[str]:
    lines = [
        "",
        f"## {title}",
        "",
        "| trial | rate Hz | updates Hz | duration s | heading RMS ° | error std ° | inside 2σ "
        "| inside 2σ, settled offset | median σ ° | mean NIS | gated | delay ms | health "
        "| restarts | real-time × | rest − motion ° |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for s in scores:
        lines.append(
            f"| {s.trial} | {s.rate_hz:.1f} | {_fmt(s.update_rate_hz or s.rate_hz, '.1f')} | "
            f"{s.duration_s:.0f} | {s.heading_rms_deg:.2f} | "
            f"{s.heading_std_deg:.2f} | {100 * s.inside_2sigma:.0f} % | "
            f"{_fmt(_percent(s.inside_2sigma_settled_offset), '.0f')} % | "
            f"{s.median_sigma_deg:.2f} | {_fmt(s.mean_nis, '.2f')} | "
            f"{100 * s.gated_share:.0f} % | "
            f"{_fmt(None if s.delay_s is None else 1e3 * s.delay_s, '.1f')} | "
            f"{s.health_verdict} | {s.restarts} | {s.realtime_factor:.0f} | "
            f"{_fmt(s.rest_minus_motion_deg, '+.2f')} |")
    if scores:
        inside = np.array([s.inside_2sigma for s in scores])
        lines += ["", f"Share inside 2σ over the trials: {100 * inside.min():.0f}–"
                  f"{100 * inside.max():.0f} % (target ≥ 85 %); gated share at most "
                  f"{100 * max(s.gated_share for s in scores):.0f} % (target ≤ 20 %)."]
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m magheading.analysis.realdata",
                                 description="Score the default estimator on BROAD trials.")
    ap.add_argument("--data", default="../shared/data/broad", help="BROAD directory")
    ap.add_argument("--out", default="docs/realdata.md", help="Markdown output (JSON beside)")
    ap.add_argument("--rate-hz", type=float, nargs="*", default=[0.0, 28.6],
                    help="Input rates: 0 = the full 285.7 Hz, else block-averaged to this rate")
    ap.add_argument("--filter-option", action="append", default=[], metavar="KEY=VALUE",
                    help="Set a FilterConfig field for every trial (repeatable; VALUE as JSON, "
                         "e.g. yaw_rate_scale=true)")
    args = ap.parse_args(argv)
    options = None
    if args.filter_option:
        from ..cli_support import filter_config_from_options
        from ..estimation.api import EstimateOptions
        from .broad_changes import BROAD_SITE

        try:
            cfg = filter_config_from_options(args.filter_option)
        except ValueError as exc:
            ap.error(str(exc))
        options = EstimateOptions(site=BROAD_SITE, config=cfg)
    if not Path(args.data).is_dir():
        print(f"no BROAD data at {args.data}: nothing to do")
        return 0
    cmd = "make realdata"
    if args.filter_option:
        cmd = ("python -m magheading.analysis.realdata "
               + " ".join(f"--filter-option {p}" for p in args.filter_option))
    runs: dict[str, list[TrialScore]] = {}
    for rate in args.rate_hz:
        title = "full rate (285.7 Hz)" if not rate else f"block-averaged to {rate:g} Hz"
        print(title)
        runs[title] = run_suite(args.data, rate or None, progress=print, options=options)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(suite_markdown(runs, cmd), encoding="utf-8")
    out.with_suffix(".json").write_text(json.dumps(
        {"command": cmd, "runs": {k: [{**asdict(s), "realtime_factor": s.realtime_factor}
                                      for s in v] for k, v in runs.items()}}, indent=1),
        encoding="utf-8")
    print(f"wrote {out} and {out.with_suffix('.json')}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
