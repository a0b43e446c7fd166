"""Abrupt own-field changes on real data: BROAD trials 36 (magnet attached) and 30 (magnet in
the room).

BROAD (Laidig et al., Data 6(7), 2021, CC BY 4.0) records a MEMS IMU with magnetometer and an
optical motion-capture reference.  Trial 36 has a magnet attached to the board mid-trial (own
field steps by ~5 µT at ~36.6 s while the board rests, and goes back at ~98–100 s during the
motion); trial 30 has a magnet standing in the room (an external disturbance).

Preparation and tuning are in :mod:`magheading.analysis.broad_changes` (µT → nT, optical
pitch/roll as attitude, optical yaw increments as heading input, 16 ms magnetometer delay as the
initial lag state, lab-sized noise and priors).  The heading is compared with the optical yaw up
to one constant offset fitted on the first 20 s.

Status (issue 4): with the motion-dependent noise, the body-fixed confirmation window and the
excitation-based re-arm of the BROAD tuning, trial 36 declares the attach (38.4 s) and the
detach (100.1 s) and nothing else, and trial 30 declares no own-field change (the room magnet's
samples are flagged as disturbed).  See tests/test_broad_changes.py.

Run:  .venv/bin/python examples/broad_magnet.py [../shared/data/broad]
"""

from __future__ import annotations

import sys
from pathlib import Path

from magheading.analysis.broad_changes import run_broad_trial

TRIALS = ("36_disturbed_attached_magnet_5cm.hdf5", "30_disturbed_stationary_magnet_C.hdf5")


def main(root: str = "../shared/data/broad") -> None:
    base = Path(root)
    for name in TRIALS:
        p = base / name
        if not p.exists():
            print(f"{p}: not found (BROAD data not available)")
            continue
        res = run_broad_trial(p)
        print(p.name)
        print(f"  heading vs optical reference (offset fitted on first 20 s): "
              f"RMSE {res.heading_rmse_deg:.2f} deg")
        print(f"  {len(res.events)} own-field change(s) declared; "
              f"{int(res.frame['disturbed'].sum())} samples flagged as external disturbance")
        for e, t in zip(res.events, res.event_times_s, strict=True):
            print(f"    at {t:7.2f} s  p={e.probability:.3f}  "
                  f"dP,dQ,dR = {e.jump['P_nT']:.0f}, {e.jump['Q_nT']:.0f}, {e.jump['R_nT']:.0f} nT")


if __name__ == "__main__":
    main(*sys.argv[1:])
