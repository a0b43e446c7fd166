"""Real-time factor of ``magheading estimate`` (log duration ÷ wall time of the robust
pipeline with default options) on simulated flights at 10 Hz and at 300 Hz.

With ``--merge`` the lines of another benchmark are read from standard input and echoed, and the
last line printed is their JSON merged with this one's keys ``estimate_realtime_factor_10hz``
and ``estimate_realtime_factor_300hz`` (targets ≥ 100 and ≥ 50).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np
import pandas as pd


def _flight(rate_hz: float, minutes: float) -> pd.DataFrame:
    """The bundled ideal-sensor scenario resampled to ``rate_hz`` (linear interpolation of
    the 10-Hz record; the heading rate is the interval mean of the interpolated heading)."""
    from magheading.scenario import simulate

    rec = simulate("textbook", seed=7, minutes=minutes)
    df = rec.data
    if rate_hz == 10.0:
        return df
    t = df["time_s"].to_numpy(float)
    tn = np.arange(t[0], t[-1], 1.0 / rate_hz)
    out = {"time_s": tn}
    for c in df.columns:
        if c in ("time_s", "time_utc", "yaw_rate_dps") or df[c].dtype == object:
            continue
        v = df[c].to_numpy(float)
        out[c] = np.interp(tn, t, np.degrees(np.unwrap(np.radians(v)))
                           if c.endswith("heading_deg") or c == "ins_yaw_deg" else v)
    cum = np.cumsum(np.r_[0.0, df["yaw_rate_dps"].to_numpy(float)[1:] * np.diff(t)])
    cn = np.interp(tn, t, cum)
    out["yaw_rate_dps"] = np.r_[0.0, np.diff(cn) * rate_hz]
    rng = np.random.default_rng(0)
    for c in ("mag_x_nT", "mag_y_nT", "mag_z_nT"):
        out[c] = out[c] + 10.0 * rng.standard_normal(tn.size)
    return pd.DataFrame(out)


def realtime_factor(rate_hz: float, minutes: float, repeats: int = 2) -> float:
    from magheading.estimation.api import EstimateOptions
    from magheading.pipeline import estimate_robust

    df = _flight(rate_hz, minutes)
    dur = float(df["time_s"].iloc[-1] - df["time_s"].iloc[0])
    estimate_robust(df.iloc[: int(30 * rate_hz)], EstimateOptions())  # compile, caches
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        estimate_robust(df, EstimateOptions())
        best = min(best, time.perf_counter() - t0)
    return dur / best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--merge", action="store_true",
                    help="echo standard input and merge its last JSON line into ours")
    a = ap.parse_args()
    other: dict = {}
    if a.merge:
        lines = sys.stdin.read().splitlines()
        if not lines:
            sys.exit("bench_estimate --merge: nothing on standard input")
        other = json.loads(lines[-1])
        for line in lines[:-1]:
            print(line)
    r10 = realtime_factor(10.0, 30.0)
    r300 = realtime_factor(300.0, 3.0)
    print(f"estimate (robust pipeline, defaults): 30 min at 10 Hz {r10:.0f}× real time, "
          f"3 min at 300 Hz {r300:.0f}× real time")
    print(json.dumps({**other, "estimate_realtime_factor_10hz": round(r10, 1),
                      "estimate_realtime_factor_300hz": round(r300, 1)}))


if __name__ == "__main__":
    main()
