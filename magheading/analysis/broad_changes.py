"""Own-field changes on the BROAD laboratory trials (issue 4): preparation, tuning, scoring.

BROAD (Laidig et al., *Data* 6(7), 2021, CC BY 4.0) is a MEMS IMU moved by hand in a lab with an
optical motion-capture reference.  It is far from the aircraft fluxgate the default tuning
describes, so the change filters need their own preparation and noise model:

* **Heading-rate input from the optical yaw.**  The reader's ``yaw_rate_dps``
  (:mod:`magheading.io.broad`) is now a tilt-aided strapdown gyro heading (10-s increments within
  ~3° of the optical ones, ~0.1°/s drift; the old Euler-rate input drifted ~150° on trial 30,
  which reaches 88° of pitch).  Here the increments of the optical yaw (``ref_heading_deg``,
  unwrapped and interpolated over marker dropouts) are still the heading input, i.e. the optical
  system plays a navigation-grade INS; the magnetometer still has to find the offset of magnetic
  north from the optical frame's axis.  (With the gyro input instead, trial 36 gives the same
  declarations and 2.8° heading RMSE, trial 30 two more declarations and 1.1°.)
* **Magnetometer delay.**  A batch calibration fit on trial 07 at the full 285.7 Hz is best with
  the magnetometer ~4–5 samples (≈16 ms; 15.4 ms by the reader's scan) behind the optical attitude (residual ~0.9 µT vs
  ~2.2 µT without shift); the filter's lag state starts at 16 ms.
* **Noise.**  Static magnetometer noise is ~0.35 µT per axis at 20 Hz, but the calibration
  residual in motion is ~1–2 µT (timing, field gradients of the room): ``mag_noise_nT`` 800 and
  1° of attitude noise.
* **Priors.**  The lab field (≈44 µT, inclination ≈69°, from the first static seconds) is not
  the main-field model's (≈50 µT at Berlin): wide T and I priors.

* **Change logic.**  Three additions of :class:`SwitchingConfig` (all off by default, on here):
  motion-dependent noise ``rate_noise_s`` = 4 ms (R += (k|ω||z|)², the residual of timing
  jitter grows with the angular rate: 1–2 µT in fast motion vs 0.35 µT at rest); a 1.5-s
  confirmation window in which the pre-change residual must be a body-fixed offset (spread ≤
  0.6 of its mean; when the attitude swept ≥ 45°, body spread ≤ 0.6 of the navigation-frame
  spread), else the samples are flagged as an external disturbance; and re-arming after a
  declaration only once the permanent coefficients are identified (σ < 0.1 of the jump σ).

Measured (20 Hz): trial 36 declares at 38.4 s (attach ~36.6 s) and 100.1 s (detach ~98.5 s)
and nothing else; trials 30 (room magnet, 96 samples flagged as disturbed) and 07 declare
nothing.  The gyro heading input gives the same declarations.  Trial 01 (slow, undisturbed)
still declares twice (≈50 and ≈159 s).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from datetime import date
from pathlib import Path
from typing import Any

import numpy as np

from ..estimation.changes import NisRule
from ..estimation.disturbance import DisturbanceConfig
from ..estimation.ekf import FilterConfig, FilterKind
from ..estimation.inputs import SiteOverride
from ..estimation.switching import ChangeEvent, ChangeMethod, SwitchingConfig

__all__ = ["BROAD_SITE", "broad_switching_config", "prepare_broad", "BroadTrialResult",
           "run_broad_trial"]

#: The laboratory (Berlin) and a date inside the trials' period; only the T/I/D priors use it.
BROAD_SITE = SiteOverride(lat_deg=52.51, lon_deg=13.33, alt_m=80.0, date=date(2020, 6, 1))


def broad_switching_config(kind: FilterKind = FilterKind.EKF) -> SwitchingConfig:
    """Change-filter tuning for BROAD trials at 20 Hz (reasons in the module docstring)."""
    fc = FilterConfig(
        kind=kind, start_window_s=20.0, mag_noise_nT=800.0, attitude_noise_deg=1.0,
        heading_rw_deg_rts=0.1, field_sigma0_nT=5000.0, inclination_sigma0_deg=5.0,
        permanent_sigma0_nT=20000.0, field_rw_nT_rts=20.0, inclination_rw_deg_rts=0.05,
        lag=True, lag_prior_s=0.016, lag_sigma0_s=0.01)
    dist = DisturbanceConfig(window_s=3.0, n_sigma=3.0, field_sigma_nT=1500.0,
                             inclination_sigma_deg=2.0, min_rotation_deg=30.0, ratio=1.5)
    return SwitchingConfig(filter=fc, jump_permanent_sigma_nT=5000.0, rearm_s=3.0,
                           disturbance_config=dist, rate_noise_s=0.004, confirm_s=1.5,
                           body_spread_max=0.6, body_nav_ratio=0.6, confirm_rotation_deg=45.0,
                           rearm_sigma_fraction=0.1, declare_nis_rule=NisRule.EITHER,
                           declare_nis_ratio=4.0)


def prepare_broad(record: Any) -> Any:
    """Trim a BROAD record to the optical span and use the optical yaw as heading input.

    Rows before the first and after the last sample with optical attitude are dropped;
    ``ins_yaw_deg`` is the optical yaw (unwrapped, linearly interpolated over dropouts) and
    ``yaw_rate_dps`` is removed so that the heading increments come from it.
    """
    from ..record import RecordError

    df = record.data
    if "ref_heading_deg" not in df:
        raise RecordError("BROAD record has no ref_heading_deg column (read it with read_broad)")
    good = np.flatnonzero(np.isfinite(df["pitch_deg"].to_numpy(float))
                          & np.isfinite(df["ref_heading_deg"].to_numpy(float)))
    if good.size < 2:
        raise RecordError("BROAD record: fewer than two rows with optical attitude")
    df = df.iloc[good[0]:good[-1] + 1].reset_index(drop=True).copy()
    t = df["time_s"].to_numpy(float)
    y = df["ref_heading_deg"].to_numpy(float)
    ok = np.isfinite(y)
    unwrapped = np.degrees(np.unwrap(np.radians(y[ok])))
    df["ins_yaw_deg"] = (np.interp(t, t[ok], unwrapped) + 180.0) % 360.0 - 180.0
    df = df.drop(columns=[c for c in ("yaw_rate_dps",) if c in df])
    return replace(record, data=df)


@dataclass(frozen=True)
class BroadTrialResult:
    """Outcome of :func:`run_broad_trial`.

    Attributes
    ----------
    frame : DataFrame
        Estimate table (times from the trimmed record's start, s).
    events : list of ChangeEvent
    t0_s : float
        Time of the first kept row in the original trial time, s (add to ``frame.time_s`` and
        event times to get trial time).
    heading_rmse_deg : float
        Heading error vs the optical yaw after removing one constant offset fitted on the first
        20 s (NaN rows skipped).
    """

    frame: Any
    events: list[ChangeEvent]
    t0_s: float
    heading_rmse_deg: float

    @property
    def event_times_s(self) -> list[float]:
        """Declared change times in trial time, s."""
        return [self.t0_s + e.time_s - float(self.frame["time_s"].iloc[0]) for e in self.events]


def run_broad_trial(path: str | Path, method: ChangeMethod = ChangeMethod.SWITCHING,
                    config: SwitchingConfig | None = None,
                    downsample_hz: float = 20.0) -> BroadTrialResult:
    """Read, prepare and run a change filter over one BROAD trial."""
    from ..estimation.switching import estimate_switching
    from ..frames import wrap_angle
    from ..io import read_log

    raw = read_log(path, downsample_hz=downsample_hz)
    rec = prepare_broad(raw)
    t_first = float(rec.data["time_s"].iloc[0])
    frame, events = estimate_switching(rec, method, config or broad_switching_config(),
                                       site=BROAD_SITE)
    t = frame["time_s"].to_numpy(float)
    d = wrap_angle(np.radians(frame["heading_mag_deg"].to_numpy(float))
                   - np.radians(rec.column("ref_heading_deg")))
    first = (t - t[0] < 20.0) & np.isfinite(d)
    off = np.angle(np.mean(np.exp(1j * d[first])))
    err = np.degrees(wrap_angle(d - off))
    ok = np.isfinite(err)
    rmse = float(np.sqrt(np.mean(err[ok] ** 2))) if ok.any() else float("nan")
    return BroadTrialResult(frame, events, t_first, rmse)
