"""Abrupt own-field changes on real data: BROAD trials 36 (magnet attached) and 30 (magnet in
the room).

BROAD (Laidig et al., Data 6(7), 2021, CC BY 4.0) records a MEMS IMU with magnetometer and an
optical motion-capture reference.  Trial 36 has a magnet attached to the sensor mid-trial (an
abrupt step of the own field, ~40 s, removed again at ~100–130 s); trial 30 has a magnet standing
in the room (an external disturbance, not a change of the carrier's own field).

Conventions (see docs/readers.md): µT → nT, the optical reference gives pitch/roll (attitude
input) and a heading relative to the optical frame, compared with our magnetic heading up to one
constant offset fitted on the first undisturbed 20 s.  The laboratory position is only needed for
the field-model prior (Berlin assumed).

Status: NOT YET MEETING THE ISSUE'S TARGETS.  With the tuning below the filter does not fit
trial 36 before the attach (NIS far above 3), so the switching filter declares a change at every
re-arm (every 10 s).  Still to do: a consistent start on BROAD (the lab field differs from the
model prior; the µT-level MEMS noise and hand-held rotations need their own R/Q), then check
attach/detach within 3 s on 36 and no declaration on 30.

Run:  .venv/bin/python examples/broad_magnet.py [../shared/data/broad]
"""

from __future__ import annotations

import sys
from dataclasses import replace
from datetime import date
from pathlib import Path

import numpy as np

from magheading.estimation.ekf import FilterConfig, FilterKind
from magheading.estimation.inputs import SiteOverride
from magheading.estimation.switching import ChangeMethod, SwitchingConfig, estimate_switching
from magheading.frames import wrap_angle
from magheading.io import read_log

SITE = SiteOverride(lat_deg=52.51, lon_deg=13.33, alt_m=80.0, date=date(2020, 6, 1))
CFG = SwitchingConfig(
    filter=FilterConfig(kind=FilterKind.EKF, start_window_s=20.0, mag_noise_nT=300.0,
                        attitude_noise_deg=0.5, field_sigma0_nT=3000.0,
                        inclination_sigma0_deg=3.0, permanent_sigma0_nT=20000.0,
                        field_rw_nT_rts=20.0, inclination_rw_deg_rts=0.05),
    jump_permanent_sigma_nT=5000.0, rearm_s=10.0)


def run_trial(path: Path) -> None:
    rec = read_log(path, downsample_hz=20.0)
    # start where the optical reference first has attitude (markers visible)
    good = np.flatnonzero(np.isfinite(rec.column("pitch_deg")) & np.isfinite(rec.column("roll_deg")))
    rec = replace(rec, data=rec.data.iloc[good[0]:].reset_index(drop=True))
    frame, events = estimate_switching(rec, ChangeMethod.SWITCHING, CFG, site=SITE)
    t = frame["time_s"].to_numpy()
    if "ref_heading_deg" in rec.data:
        ref = np.radians(rec.column("ref_heading_deg"))
        est = np.radians(frame["heading_mag_deg"].to_numpy())
        d = wrap_angle(est - ref)
        first = (t - t[0] < 20.0) & np.isfinite(d)
        off = np.angle(np.mean(np.exp(1j * d[first])))
        err = np.degrees(wrap_angle(d - off))
        ok = np.isfinite(err)
        print(f"  heading vs optical reference (offset fitted on first 20 s): "
              f"RMSE {np.sqrt(np.mean(err[ok] ** 2)):.2f} deg")
    print(f"  {len(events)} own-field change(s) declared; {int(frame['disturbed'].sum())} samples "
          "flagged as external disturbance")
    for e in events:
        print(f"    at {e.time_s - t[0]:7.2f} s  p={e.probability:.3f}  "
              f"dP,dQ,dR = {e.jump['P_nT']:.0f}, {e.jump['Q_nT']:.0f}, {e.jump['R_nT']:.0f} nT")


def main(root: str = "../shared/data/broad") -> None:
    base = Path(root)
    for name in ("36_disturbed_attached_magnet_5cm.hdf5", "30_disturbed_stationary_magnet_C.hdf5"):
        p = base / name
        if not p.exists():
            print(f"{p}: not found (BROAD data not available)")
            continue
        print(p.name)
        run_trial(p)


if __name__ == "__main__":
    main(*sys.argv[1:])
