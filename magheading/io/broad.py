"""BROAD benchmark trials (Laidig et al., *Data* 6(7), 2021, CC BY 4.0): ``.hdf5`` or ``.mat``.

File contents: ``imu_gyr`` (rad/s), ``imu_acc`` (m/s²), ``imu_mag`` (µT), all in the IMU's own
sensor frame; ``opt_quat`` (unit quaternion ``w, x, y, z`` of the IMU sensor frame relative to the
ENU frame of the optical system, NaN while markers are lost), ``opt_pos`` (m), ``movement``
(bool), ``sampling_rate`` (Hz, 285.714…).

Frames and conversions
----------------------
* The IMU axes are right-handed with **z up when the board lies flat** (a resting IMU measures
  ``acc ≈ [0, 0, +9.8]`` m/s²).  The default sensor → body map is ``"x,-y,-z"`` (FLU → FRD:
  body x = sensor x, body y = −sensor y, body z = −sensor z); override with ``axis_map``.
* Magnetometer µT × 1000 → nT, then ``M_bs``; gyro rad/s, then ``M_bs``.
* Reference attitude: ``R_es`` (sensor → ENU) from ``opt_quat`` (scipy order x, y, z, w);
  ``C_nb = M_ne · R_es · M_bsᵀ`` with ``M_ne = [[0,1,0],[1,0,0],[0,0,−1]]`` (ENU → NED), then ZYX
  Euler angles.  ``ref_heading_deg`` is the yaw relative to the optical frame's north axis
  (ENU +y), which is **not** magnetic or geographic north: only its increments are meaningful.
* ``yaw_rate_dps`` comes from the IMU gyro (Euler heading rate with the optical pitch/roll; short
  optical dropouts are bridged by linear interpolation of the angles for this computation only),
  as interval means over the output stamps.  ``pitch_deg``/``roll_deg`` stay NaN where the
  optical reference is lost; their count is in ``meta["nan_attitude_rows"]``.
* ``downsample_hz`` block-averages ``factor = round(fs / downsample_hz)`` consecutive samples:
  field and accelerometer by arithmetic mean, the reference quaternion by the normalized mean of
  sign-aligned quaternions (NaN if any sample of the block is NaN), time stamp = block mean time.
  The heading rate is still computed at the full rate and then averaged exactly over the new
  intervals.

Extra columns (ignored by the validator with a warning): ``ref_heading_deg``, ``acc_x_mps2``,
``acc_y_mps2``, ``acc_z_mps2`` (body axes, specific force), ``movement``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from magheading.frames import axis_map_matrix
from magheading.io.generic import euler_yaw_rate, interval_mean_rate
from magheading.record import FlightRecord, RecordError

__all__ = ["read_broad", "is_broad_hdf5", "M_NED_ENU"]

#: ENU → NED component map.
M_NED_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
_KEYS = ("imu_gyr", "imu_acc", "imu_mag", "opt_quat")


def is_broad_hdf5(path: str | Path) -> bool:
    """True if the HDF5 file has the BROAD datasets."""
    import h5py

    try:
        with h5py.File(path, "r") as f:
            return all(k in f for k in _KEYS)
    except OSError:
        return False


def _load(path: Path) -> dict[str, Any]:
    suffix = path.suffix.lower()
    try:
        if suffix == ".mat":
            import scipy.io as sio

            m = sio.loadmat(path)
            data = {k: np.asarray(m[k]) for k in m if not k.startswith("__")}
            if "sampling_rate" in data:
                data["sampling_rate"] = float(np.asarray(data["sampling_rate"]).ravel()[0])
            if "movement" in data:
                data["movement"] = np.asarray(data["movement"]).ravel().astype(bool)
        else:
            import h5py

            with h5py.File(path, "r") as f:
                data = {k: f[k][()] for k in f.keys()}
                if "sampling_rate" in f.attrs:
                    data["sampling_rate"] = float(f.attrs["sampling_rate"])
    except (OSError, ValueError) as exc:
        raise RecordError(f"{path}: cannot be read as a BROAD trial ({exc})") from exc
    except Exception as exc:  # scipy/h5py raise assorted types on corrupt files
        raise RecordError(f"{path}: cannot be read ({type(exc).__name__}: {exc})") from exc
    missing = [k for k in (*_KEYS, "sampling_rate") if k not in data]
    if missing:
        raise RecordError(f"{path}: not a BROAD trial, missing {', '.join(missing)}")
    n = len(data["imu_mag"])
    for k in _KEYS:
        if data[k].ndim != 2 or len(data[k]) != n:
            raise RecordError(
                f"{path}: dataset '{k}' has shape {data[k].shape}, expected ({n}, 3|4)"
            )
    return data


def _block_mean(x: np.ndarray, m: int) -> np.ndarray:
    nb = len(x) // m
    return x[: nb * m].reshape(nb, m, *x.shape[1:]).mean(axis=1)


def read_broad(
    path: str | Path,
    *,
    axis_map: str = "x,-y,-z",
    downsample_hz: float | None = None,
) -> FlightRecord:
    """Read a BROAD trial into a canonical record (conventions in the module docstring).

    Parameters
    ----------
    path : path
        ``.hdf5`` or ``.mat`` trial file.
    axis_map : str
        Sensor → body FRD map (default ``"x,-y,-z"``).
    downsample_hz : float, optional
        Target rate for block averaging (e.g. 50); ``None`` keeps 285.7 Hz.

    Raises
    ------
    RecordError
        Unreadable file, missing datasets, bad axis map or downsampling rate.
    """
    path = Path(path)
    if not path.exists():
        raise RecordError(f"{path}: no such file")
    data = _load(path)
    fs = float(data["sampling_rate"])
    try:
        m_bs = axis_map_matrix(axis_map)
    except ValueError as exc:
        raise RecordError(f"{path}: {exc}") from exc
    from scipy.spatial.transform import Rotation

    n = len(data["imu_mag"])
    t = np.arange(n) / fs
    mag_b = (np.asarray(data["imu_mag"], float) * 1.0e3) @ m_bs.T
    gyr_b = np.asarray(data["imu_gyr"], float) @ m_bs.T
    acc_b = np.asarray(data["imu_acc"], float) @ m_bs.T
    quat = np.asarray(data["opt_quat"], float)
    ok = np.isfinite(quat).all(axis=1) & (np.linalg.norm(np.nan_to_num(quat), axis=1) > 0.5)

    def euler(qwxyz: np.ndarray, valid: np.ndarray) -> np.ndarray:
        out = np.full((len(qwxyz), 3), np.nan)
        if valid.any():
            r_es = Rotation.from_quat(qwxyz[valid][:, [1, 2, 3, 0]]).as_matrix()
            c_nb = M_NED_ENU @ r_es @ m_bs.T
            out[valid] = Rotation.from_matrix(c_nb).as_euler("ZYX")
        return out

    eul_full = euler(quat, ok)
    # heading rate from the gyro at full rate; optical dropouts bridged for this only
    if ok.sum() < 2:
        raise RecordError(f"{path}: the optical reference has fewer than two valid samples")
    pitch_f = np.interp(t, t[ok], eul_full[ok, 1])
    roll_f = np.interp(t, t[ok], np.unwrap(eul_full[ok, 2]))
    psi_dot = euler_yaw_rate(gyr_b, pitch_f, roll_f)

    meta: dict[str, Any] = {
        "source": str(path),
        "source_format": "broad",
        "sampling_rate_hz": fs,
        "axis_map": m_bs.tolist(),
        "conversions": [
            "imu_mag µT × 1000 → nT, sensor → body FRD by the axis map",
            "imu_gyr rad/s → Euler heading rate (q sin γ + r cos γ)/cos ϑ, interval means",
            "opt_quat (w,x,y,z, sensor→ENU) → C_nb = M_ne R_es M_bsᵀ → ZYX Euler",
        ],
        "reference_heading": "ref_heading_deg is relative to the optical frame's north axis",
        "info": str(data.get("info", ""))[:400],
    }
    movement = np.asarray(data.get("movement", np.zeros(n, bool))).ravel().astype(float)
    if downsample_hz is None:
        t_out, mag_o, acc_o, eul_o, mov_o = t, mag_b, acc_b, eul_full, movement
        rate = interval_mean_rate(t, psi_dot, t)
    else:
        if not downsample_hz > 0 or downsample_hz > fs:
            raise RecordError(f"{path}: downsample_hz must be in (0, {fs:g}], got {downsample_hz}")
        m = max(1, int(round(fs / downsample_hz)))
        t_out = _block_mean(t, m)
        mag_o = _block_mean(mag_b, m)
        acc_o = _block_mean(acc_b, m)
        mov_o = _block_mean(movement, m)
        nb = len(t_out)
        qb = quat[: nb * m].reshape(nb, m, 4).copy()
        sign = np.sign(np.einsum("bmi,bi->bm", np.nan_to_num(qb), np.nan_to_num(qb[:, 0, :])))
        sign[sign == 0] = 1.0
        qm = (qb * sign[..., None]).sum(axis=1)
        qm /= np.linalg.norm(qm, axis=1, keepdims=True)
        valid = np.isfinite(qm).all(axis=1)
        eul_o = euler(qm, valid)
        rate = interval_mean_rate(t, psi_dot, t_out)
        meta["downsampling"] = f"block mean of {m} samples → {fs / m:.4g} Hz"
        meta["conversions"].append(meta["downsampling"])
    nan_att = ~np.isfinite(eul_o[:, 1])
    meta["nan_attitude_rows"] = int(nan_att.sum())
    df = pd.DataFrame(
        {
            "time_s": t_out - t_out[0],
            "mag_x_nT": mag_o[:, 0],
            "mag_y_nT": mag_o[:, 1],
            "mag_z_nT": mag_o[:, 2],
            "pitch_deg": np.degrees(eul_o[:, 1]),
            "roll_deg": np.degrees(eul_o[:, 2]),
            "yaw_rate_dps": np.degrees(rate),
            "ref_heading_deg": np.mod(np.degrees(eul_o[:, 0]), 360.0),
            "acc_x_mps2": acc_o[:, 0],
            "acc_y_mps2": acc_o[:, 1],
            "acc_z_mps2": acc_o[:, 2],
            "movement": mov_o,
        }
    )
    return FlightRecord(df, meta)
