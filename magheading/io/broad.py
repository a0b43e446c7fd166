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
  ``pitch_deg``/``roll_deg`` stay NaN where the optical reference is lost; their count is in
  ``meta["nan_attitude_rows"]``.

Heading rate (``yaw_rate_dps``): strapdown integration of the gyro
-----------------------------------------------------------------
The Euler-rate formula ``ψ̇ = (q sin γ + r cos γ)/cos ϑ`` divides by ``cos ϑ``; BROAD trials reach
88–89° of pitch, where it amplifies every error of the attitude used in it, and its integral
drifted by ~150° over trials 07 and 30.  The reader therefore integrates the gyro as an attitude:

1. gyro bias: by default (``gyro_bias="initial_rest"``) the mean gyro over the rest phase that
   opens every trial (``movement`` false before the first motion, ≥ 1 s needed) is subtracted,
   as an INS does at alignment; ``"none"`` or an explicit 3-vector (body axes, rad/s) are
   accepted;
2. gyro timing: the gyro samples lag the optical attitude by about one sample; ``gyro_delay_s``
   (default :data:`GYRO_DELAY_S`, 4.2 ms = 1.2 samples, the best match of the gyro with the
   optical body rate on each of trials 01, 07, 30, 36) shifts them back by linear
   interpolation;
3. ``C_nb,k = C_nb,k−1 · exp([ω̄_k ×] Δt)`` with ω̄_k the mean of the two gyro samples of the
   interval (body-frame rotation increments, :class:`scipy.spatial.transform.Rotation`),
   started from the optical attitude at the first valid optical sample (integrated backwards
   for earlier samples);
4. tilt aiding (``tilt_aiding=True``, default): every :data:`TILT_BLOCK` samples (28 ms) where
   the optical attitude exists, the integrated attitude is turned by the smallest rotation that
   puts its down axis onto the optical one.  That rotation is about a horizontal axis and uses
   only the optical pitch/roll — never the optical heading — so the heading stays a pure gyro
   heading while its vertical agrees with the ``pitch_deg``/``roll_deg`` columns (as in an INS
   whose vertical is aided and whose azimuth is free).  Without it the MEMS gyro's scale and
   axis errors tilt the attitude by ~10° over trial 30 and the heading follows;
5. ``yaw_rate_dps[k]`` = wrapped difference of the ZYX yaw of the integrated attitude
   (interpolated by slerp at the output stamps) over ``(t_{k−1}, t_k]`` divided by the step; row
   0 repeats row 1.

Near gimbal lock the Euler heading itself is ill-defined: as ``|ϑ| → 90°`` yaw and roll become
one rotation, and a small tilt change moves the yaw by a lot.  The integrated attitude stays
well defined there, so the heading is right again as soon as the pitch leaves that
neighbourhood; increments are wrapped to (−180°, 180°], so a pass through ±90° (yaw and roll
jump by 180°) gives a ±180° step, consistent modulo 360° with the jump of the attitude
columns.  Rows with ``|pitch| > 85°`` (reference pitch, strapdown pitch where it is missing)
are counted in ``meta["gimbal_lock_rows"]`` and their time spans listed in
``meta["gimbal_lock_spans_s"]``; estimators should not trust heading-sensitive residuals there.

Magnetometer timing
-------------------
``mag_delay_s`` (default 0: the file's stamps are kept) declares that the magnetometer sample
stamped ``t`` measured the field at ``t − mag_delay_s``.  The output rows stay the
magnetometer samples; their time becomes ``t − mag_delay_s`` and the attitude (slerp),
accelerometer, ``movement`` and integrated heading are evaluated there.  Rows that fall outside
the recording are dropped and counted in ``meta["dropped_mag_rows"]``.  A batch calibration on
trial 07 fits best with the magnetometer :data:`MEASURED_MAG_DELAY_S` (15.4 ms; 15.6 ms on
trial 01) behind the optical attitude (see ``docs/readers.md``); the change filters of
:mod:`magheading.analysis.broad_changes` estimate that lag as a state, which is why the reader
does not apply it by default.

Downsampling
------------
``downsample_hz`` block-averages ``factor = round(fs / downsample_hz)`` consecutive samples:
field and accelerometer by arithmetic mean, the reference quaternion by the normalized mean of
sign-aligned quaternions (NaN if any sample of the block is NaN), time stamp = block mean time.
The heading increments are taken from the full-rate integrated attitude at the new stamps.

Extra columns (ignored by the validator with a warning): ``ref_heading_deg``, ``acc_x_mps2``,
``acc_y_mps2``, ``acc_z_mps2`` (body axes, specific force), ``movement``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import ArrayLike
from scipy.spatial.transform import Rotation

from magheading.frames import axis_map_matrix
from magheading.record import FlightRecord, RecordError

__all__ = [
    "read_broad",
    "is_broad_hdf5",
    "strapdown_attitude",
    "M_NED_ENU",
    "GYRO_DELAY_S",
    "MEASURED_MAG_DELAY_S",
    "GIMBAL_LOCK_PITCH_DEG",
    "TILT_BLOCK",
]

#: Gyro lag behind the optical attitude, s (trials 01, 07, 30, 36; see docs/readers.md).
GYRO_DELAY_S = 0.0042
#: Magnetometer lag behind the optical attitude measured on trial 07, s (not applied by default).
MEASURED_MAG_DELAY_S = 0.0155
#: Rows with |pitch| above this are flagged as the gimbal-lock neighbourhood, degrees.
GIMBAL_LOCK_PITCH_DEG = 85.0
#: Samples between tilt corrections of the strapdown attitude (28 ms at 285.7 Hz).
TILT_BLOCK = 8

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
            data: dict[str, Any] = {k: np.asarray(m[k]) for k in m if not k.startswith("__")}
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
    """Block means of ``m`` rows: the one implementation the filter's update-rate limit uses
    (:func:`magheading.estimation.ratelimit.block_mean`)."""
    from ..estimation.ratelimit import block_mean

    return block_mean(x, m)


def _wrap(a: np.ndarray) -> np.ndarray:
    """Angles wrapped to (−π, π]."""
    return np.pi - np.mod(np.pi - a, 2.0 * np.pi)


def _prefix_products(inc: Rotation) -> Rotation:
    """``P[0] = I``, ``P[k] = inc[0] · inc[1] ⋯ inc[k−1]`` (log-depth scan, shape (N+1,))."""
    p = inc
    step = 1
    while step < len(p):
        p = Rotation.concatenate([p[:step], p[:-step] * p[step:]])
        step *= 2
    return Rotation.concatenate([Rotation.identity(), p])


def _slerp_at(
    t_src: np.ndarray, rot: Rotation, valid: np.ndarray, t_dst: np.ndarray
) -> tuple[Rotation, np.ndarray]:
    """Rotations at ``t_dst`` by slerp between neighbouring samples.

    Returns the rotations (identity where undefined) and a validity mask: both neighbours
    valid (or the destination exactly on a valid sample) and inside the source span.
    """
    n = len(t_src)
    idx = np.clip(np.searchsorted(t_src, t_dst, side="right") - 1, 0, n - 2)
    frac = (t_dst - t_src[idx]) / (t_src[idx + 1] - t_src[idx])
    inside = (frac >= -1e-9) & (frac <= 1.0 + 1e-9)
    frac = np.clip(frac, 0.0, 1.0)
    ok = inside & valid[idx] & ((frac <= 1e-12) | valid[idx + 1])
    ok |= inside & (frac >= 1.0 - 1e-12) & valid[idx + 1]
    a, b = rot[idx], rot[idx + 1]
    rel = (a.inv() * b).as_rotvec()
    out = a * Rotation.from_rotvec(frac[:, None] * rel)
    return out, ok


def _tilt_fix(c_nb: Rotation, c_ref: Rotation) -> Rotation:
    """Smallest body-frame rotation ``Q`` with ``(C Q)ᵀ e_z = C_refᵀ e_z`` (down axes aligned)."""
    d_s = c_nb.inv().apply([0.0, 0.0, 1.0])
    d_o = c_ref.inv().apply([0.0, 0.0, 1.0])
    axis = np.cross(d_o, d_s)
    s = float(np.linalg.norm(axis))
    if s < 1e-15:
        return Rotation.identity()
    ang = float(np.arctan2(s, float(np.dot(d_o, d_s))))
    return Rotation.from_rotvec(axis / s * ang)


def strapdown_attitude(
    t: np.ndarray,
    gyro_b: np.ndarray,
    c_ref: Rotation,
    ref_valid: np.ndarray,
    *,
    tilt_aiding: bool = True,
    block: int = 8,
) -> Rotation:
    """Integrate body rates into ``C_nb`` at every sample.

    Parameters
    ----------
    t : ndarray, shape (N,)
        Sample times, s, strictly increasing.
    gyro_b : ndarray, shape (N, 3)
        Body FRD rates, rad/s (bias removed).
    c_ref : Rotation, shape (N,)
        Reference ``C_nb`` (body → NED); only used where ``ref_valid``.
    ref_valid : ndarray of bool, shape (N,)
        At least one sample must be valid.
    tilt_aiding : bool
        Align the integrated down axis with the reference one every ``block`` samples.
    block : int
        Samples between tilt corrections.

    Returns
    -------
    Rotation, shape (N,)
        Integrated ``C_nb``; equal to the reference at the first valid reference sample.
    """
    n = len(t)
    dth = 0.5 * (gyro_b[1:] + gyro_b[:-1]) * np.diff(t)[:, None]
    prod = _prefix_products(Rotation.from_rotvec(dth))  # prod[k]: increments up to sample k
    i0 = int(np.argmax(ref_valid))
    starts = np.arange(i0, n, max(1, int(block)))
    start_att = [c_ref[i0]]
    for j in range(1, len(starts)):
        a, b = starts[j - 1], starts[j]
        c = start_att[-1] * (prod[a].inv() * prod[b])
        if tilt_aiding and ref_valid[b]:
            c = c * _tilt_fix(c, c_ref[b])
        start_att.append(c)
    base = Rotation.concatenate(start_att)
    blk = np.zeros(n, dtype=int)
    blk[i0:] = (np.arange(i0, n) - i0) // max(1, int(block))
    anchor = starts[blk]
    out = base[blk] * (prod[anchor].inv() * prod)
    if i0 > 0:  # before the first reference sample: the same integration run backwards
        early = np.arange(i0)
        back = c_ref[i0] * (prod[i0].inv() * prod[early])
        q = out.as_quat()
        q[early] = back.as_quat()
        out = Rotation.from_quat(q)
    return out


def _initial_rest_bias(gyro_b: np.ndarray, movement: np.ndarray | None, fs: float) -> np.ndarray:
    if movement is None or not movement.any():
        raise ValueError("gyro_bias='initial_rest' needs the 'movement' flags")
    first = int(np.argmax(movement))
    if first < fs:
        raise ValueError(
            f"gyro_bias='initial_rest': the opening rest lasts {first / fs:.2f} s (< 1 s)"
        )
    return gyro_b[:first].mean(axis=0)


def _spans(t: np.ndarray, flag: np.ndarray) -> list[list[float]]:
    if not flag.any():
        return []
    d = np.diff(np.r_[0, flag.astype(int), 0])
    on, off = np.flatnonzero(d == 1), np.flatnonzero(d == -1) - 1
    return [[round(float(t[a]), 3), round(float(t[b]), 3)] for a, b in zip(on, off, strict=True)]


def read_broad(
    path: str | Path,
    *,
    axis_map: str = "x,-y,-z",
    downsample_hz: float | None = None,
    gyro_bias: str | ArrayLike = "initial_rest",
    gyro_delay_s: float = GYRO_DELAY_S,
    mag_delay_s: float = 0.0,
    tilt_aiding: bool = True,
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
    gyro_bias : {"initial_rest", "none"} or array_like, shape (3,)
        Gyro bias handling; an array is the bias in body axes, rad/s.
    gyro_delay_s : float
        Lag of the gyro behind the optical attitude, s (the gyro is shifted back by it).
    mag_delay_s : float
        Lag of the magnetometer behind the optical attitude, s (default 0: stamps kept).
    tilt_aiding : bool
        Keep the integrated attitude's vertical on the optical one (heading stays gyro-only).

    Raises
    ------
    RecordError
        Unreadable file, missing datasets, bad axis map, option or downsampling rate.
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
    for name, val in (("gyro_delay_s", gyro_delay_s), ("mag_delay_s", mag_delay_s)):
        if not np.isfinite(val) or abs(val) > 1.0:
            raise RecordError(f"{path}: {name} must be a finite delay within ±1 s, got {val}")

    n = len(data["imu_mag"])
    t = np.arange(n) / fs
    mag_b = (np.asarray(data["imu_mag"], float) * 1.0e3) @ m_bs.T
    gyr_b = np.asarray(data["imu_gyr"], float) @ m_bs.T
    acc_b = np.asarray(data["imu_acc"], float) @ m_bs.T
    quat = np.asarray(data["opt_quat"], float)
    ok = np.isfinite(quat).all(axis=1) & (np.linalg.norm(np.nan_to_num(quat), axis=1) > 0.5)
    if ok.sum() < 2:
        raise RecordError(f"{path}: the optical reference has fewer than two valid samples")
    has_movement = "movement" in data
    movement = np.asarray(data.get("movement", np.zeros(n, bool))).ravel().astype(bool)

    # reference C_nb at full rate (identity where the markers are lost)
    q_xyzw = np.where(ok[:, None], quat, [1.0, 0.0, 0.0, 0.0])[:, [1, 2, 3, 0]]
    c_ref = Rotation.from_matrix(M_NED_ENU @ Rotation.from_quat(q_xyzw).as_matrix() @ m_bs.T)

    # gyro: bias, timing, strapdown integration
    if isinstance(gyro_bias, str):
        if gyro_bias == "initial_rest":
            try:
                bias = _initial_rest_bias(gyr_b, movement if has_movement else None, fs)
            except ValueError as exc:
                raise RecordError(f"{path}: {exc}") from exc
        elif gyro_bias == "none":
            bias = np.zeros(3)
        else:
            raise RecordError(
                f"{path}: gyro_bias must be 'initial_rest', 'none' or 3 numbers, got {gyro_bias!r}"
            )
    else:
        bias = np.asarray(gyro_bias, float).ravel()
        if bias.shape != (3,) or not np.isfinite(bias).all():
            raise RecordError(f"{path}: gyro_bias must have 3 finite values (rad/s, body axes)")
    gyr_c = gyr_b - bias
    if gyro_delay_s != 0.0:
        gyr_c = np.column_stack([np.interp(t + gyro_delay_s, t, gyr_c[:, i]) for i in range(3)])
    c_sd = strapdown_attitude(t, gyr_c, c_ref, ok, tilt_aiding=tilt_aiding, block=TILT_BLOCK)

    # magnetometer timing: rows are the magnetometer samples at t - mag_delay_s
    t_mag = t - mag_delay_s
    keep = (t_mag >= t[0] - 1e-12) & (t_mag <= t[-1] + 1e-12)
    dropped = int((~keep).sum())
    if keep.sum() < 2:
        raise RecordError(f"{path}: mag_delay_s={mag_delay_s} leaves fewer than two rows")
    t_mag, mag_k = t_mag[keep], mag_b[keep]
    if mag_delay_s != 0.0:
        r_at, ok_at = _slerp_at(t, c_ref, ok, t_mag)
        q_at = np.where(ok_at[:, None], r_at.as_quat()[:, [3, 0, 1, 2]], np.nan)
        acc_k = np.column_stack([np.interp(t_mag, t, acc_b[:, i]) for i in range(3)])
        mov_k = np.interp(t_mag, t, movement.astype(float))
    else:
        q_at = np.where(ok[:, None], quat, np.nan)[keep]
        acc_k, mov_k = acc_b[keep], movement.astype(float)[keep]

    def euler(qwxyz: np.ndarray) -> np.ndarray:
        valid = np.isfinite(qwxyz).all(axis=1)
        out = np.full((len(qwxyz), 3), np.nan)
        if valid.any():
            r_es = Rotation.from_quat(qwxyz[valid][:, [1, 2, 3, 0]]).as_matrix()
            out[valid] = Rotation.from_matrix(M_NED_ENU @ r_es @ m_bs.T).as_euler("ZYX")
        return out

    meta: dict[str, Any] = {
        "source": str(path),
        "source_format": "broad",
        "sampling_rate_hz": fs,
        "axis_map": m_bs.tolist(),
        "conversions": [
            "imu_mag µT × 1000 → nT, sensor → body FRD by the axis map",
            "imu_gyr rad/s → strapdown C_nb (body-frame increments"
            + (", tilt aided by the optical vertical" if tilt_aiding else "")
            + ") → wrapped ZYX-yaw increments / Δt",
            "opt_quat (w,x,y,z, sensor→ENU) → C_nb = M_ne R_es M_bsᵀ → ZYX Euler",
        ],
        "yaw_rate": "gyro strapdown" + (" (tilt-aided)" if tilt_aiding else ""),
        "gyro_bias_rad_s": bias.tolist(),
        "gyro_bias_source": gyro_bias if isinstance(gyro_bias, str) else "given",
        "gyro_delay_s": float(gyro_delay_s),
        "mag_delay_s": float(mag_delay_s),
        "dropped_mag_rows": dropped,
        "reference_heading": "ref_heading_deg is relative to the optical frame's north axis",
        "info": str(data.get("info", ""))[:400],
    }
    if downsample_hz is None:
        t_out, mag_o, acc_o, mov_o, q_o = t_mag, mag_k, acc_k, mov_k, q_at
    else:
        if not downsample_hz > 0 or downsample_hz > fs:
            raise RecordError(f"{path}: downsample_hz must be in (0, {fs:g}], got {downsample_hz}")
        m = max(1, int(round(fs / downsample_hz)))
        t_out = _block_mean(t_mag, m)
        mag_o = _block_mean(mag_k, m)
        acc_o = _block_mean(acc_k, m)
        mov_o = _block_mean(mov_k, m)
        nb = len(t_out)
        qb = q_at[: nb * m].reshape(nb, m, 4).copy()
        sign = np.sign(np.einsum("bmi,bi->bm", np.nan_to_num(qb), np.nan_to_num(qb[:, 0, :])))
        sign[sign == 0] = 1.0
        q_o = (qb * sign[..., None]).sum(axis=1)
        q_o /= np.linalg.norm(q_o, axis=1, keepdims=True)
        meta["downsampling"] = f"block mean of {m} samples → {fs / m:.4g} Hz"
        meta["conversions"].append(meta["downsampling"])
    if len(t_out) < 2:
        raise RecordError(f"{path}: fewer than two output rows")
    eul_o = euler(q_o)
    att_sd, _ = _slerp_at(t, c_sd, np.ones(n, bool), t_out)
    eul_sd = att_sd.as_euler("ZYX")
    rate = np.empty(len(t_out))
    rate[1:] = _wrap(np.diff(eul_sd[:, 0])) / np.diff(t_out)
    rate[0] = rate[1]

    nan_att = ~np.isfinite(eul_o[:, 1])
    meta["nan_attitude_rows"] = int(nan_att.sum())
    pitch_any = np.where(nan_att, eul_sd[:, 1], eul_o[:, 1])
    lock = np.abs(pitch_any) > np.radians(GIMBAL_LOCK_PITCH_DEG)
    meta["gimbal_lock_pitch_deg"] = GIMBAL_LOCK_PITCH_DEG
    meta["gimbal_lock_rows"] = int(lock.sum())
    meta["gimbal_lock_spans_s"] = _spans(t_out - t_out[0], lock)
    meta["time_origin_s"] = float(t_out[0])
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
