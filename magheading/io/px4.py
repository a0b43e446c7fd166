"""PX4 ULog ``.ulg`` logs (read with pyulog).

Topics used
-----------
``sensor_mag``            ``x, y, z``: gauss, sensor frame, multi-instance with ``device_id``.
                          **Raw** since PX4 v1.12 (the calibration moved from the drivers into the
                          sensors module); in v1.11 and earlier the driver had already applied
                          ``CAL_MAGn_*OFF/SCALE`` (only the rotation was still to come).
``vehicle_magnetometer``  ``magnetometer_ga[0..2]``: gauss (1 G = 10⁵ nT), **body frame, with
                          PX4's calibration applied** ``R·S·(raw − OFF)``; one voted instance in
                          old logs, one per sensor (with ``device_id``) in newer ones.
``vehicle_attitude``      ``q[0..3]``: Hamilton quaternion ``w, x, y, z`` rotating body FRD into
                          NED → ZYX Euler yaw, pitch, roll.
``vehicle_angular_velocity``  ``xyz[0..2]``: body rates rad/s (``sensor_combined.gyro_rad`` as
                          fallback) → Euler heading rate, interval means on the MAG stamps.
``vehicle_gps_position``  ``lat, lon`` (deg × 1e7), ``alt_ellipsoid`` (mm, WGS84 ellipsoid),
                          ``time_utc_usec`` for UTC.

Which magnetometer (``mag_source="auto"``, the default)
--------------------------------------------------------
The **primary** magnetometer is the device id in ``CAL_MAG_PRIME`` (v1.11 and earlier), else
``sensor_selection.mag_device_id``, ``sensors_status_mag.device_id_primary`` or
``estimator_sensor_bias.mag_device_id``; its calibration slot ``n`` is the ``CAL_MAGn_ID`` equal
to that id.  The reader takes the primary's raw ``sensor_mag`` (v1.12+, when logged with at least
half the samples of ``vehicle_magnetometer``) rotated into body axes with the rotation PX4
applies, else ``vehicle_magnetometer`` (the primary's instance), which PX4 had already
calibrated.  ``record.meta["mag_input"]`` (:class:`magheading.onboard.MagInput`) says which and
carries the on-board correction ``R·S·(raw − OFF)`` read from ``CAL_MAGn_XOFF…``, ``XSCALE…``,
``XODIAG…`` (absent: 0) so that an export can be composed with it; it is ``unknown`` when those
parameters are missing, change during the log, or include power compensation
(``CAL_MAG_COMP_TYP`` with non-zero ``CAL_MAGn_*COMP``).

``R`` is the ``CAL_MAGn_ROT`` enum (external sensor) or ``SENS_BOARD_ROT`` (internal), times the
board level adjustment ``SENS_BOARD_X/Y/Z_OFF`` (Euler 321, degrees) — which v1.11 applied to the
internal sensors only (the sample log's external MAG1 equals its ``vehicle_magnetometer``
exactly with ``CAL_MAG1_ROT = 0`` and non-zero level offsets).

All topic times are the ULog ``timestamp`` (µs since boot).  The field and attitude of PX4 logs are
not independent when the EKF fuses the magnetometer (the heading is then no external reference).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from magheading.frames import axis_map_matrix
from magheading.io.generic import assemble_on_mag_stamps
from magheading.onboard import APPLIED, META_KEY, RAW, UNKNOWN, MagInput
from magheading.record import FlightRecord, RecordError

__all__ = ["read_px4", "read_px4_topics", "Px4Topics", "select_magnetometer",
           "px4_rotation", "GAUSS_TO_NT"]

#: nT per gauss.
GAUSS_TO_NT = 1.0e5

# PX4 ``Rotation`` enum (src/lib/conversion/rotation.h): value → (roll, pitch, yaw) in degrees
_PX4_ROT: tuple[tuple[int, int, int], ...] = (
    (0, 0, 0), (0, 0, 45), (0, 0, 90), (0, 0, 135), (0, 0, 180), (0, 0, 225), (0, 0, 270),
    (0, 0, 315), (180, 0, 0), (180, 0, 45), (180, 0, 90), (180, 0, 135), (0, 180, 0),
    (180, 0, 225), (180, 0, 270), (180, 0, 315), (90, 0, 0), (90, 0, 45), (90, 0, 90),
    (90, 0, 135), (270, 0, 0), (270, 0, 45), (270, 0, 90), (270, 0, 135), (0, 90, 0),
    (0, 270, 0), (0, 180, 90), (0, 180, 270), (90, 90, 0), (180, 90, 0), (270, 90, 0),
    (90, 180, 0), (270, 180, 0), (90, 270, 0), (180, 270, 0), (270, 270, 0), (90, 180, 90),
    (90, 0, 270), (90, 68, 293), (0, 315, 0), (90, 315, 0), (270, 0, 180), (270, 0, 270),
    (0, 90, 180), (0, 9, 180), (0, 45, 0), (270, 0, 225), (270, 0, 315),
)
_V1_12 = 0x010C0000
_TOPICS = ["vehicle_magnetometer", "sensor_mag", "vehicle_attitude", "vehicle_angular_velocity",
           "sensor_combined", "vehicle_gps_position", "sensor_selection", "sensors_status_mag",
           "estimator_sensor_bias"]


def _euler321(roll_deg: float, pitch_deg: float, yaw_deg: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_euler("ZYX", [yaw_deg, pitch_deg, roll_deg], degrees=True).as_matrix()


def px4_rotation(value: int) -> np.ndarray:
    """Sensor→body matrix of PX4's ``Rotation`` enum value (``CAL_MAGn_ROT``, ``SENS_BOARD_ROT``):
    ``R_z(yaw) R_y(pitch) R_x(roll)`` of the enum's angles.

    Raises
    ------
    ValueError
        Unknown value.
    """
    v = int(value)
    if not 0 <= v < len(_PX4_ROT):
        raise ValueError(f"PX4 rotation {v} is not one of 0..{len(_PX4_ROT) - 1}")
    r = _euler321(*_PX4_ROT[v])
    return np.where(np.abs(r) < 1e-12, 0.0, r)


@dataclass
class Px4Topics:
    """The parts of a ULog the reader uses (what :func:`read_px4` parses; tests build their own).

    Attributes
    ----------
    topics : dict
        ``(name, multi_id) → {field: ndarray}`` as pyulog's ``data_list`` gives them.
    params : dict
        Initial parameters.
    changed : list of (timestamp_us, name, value)
        Parameter changes during the log.
    version : int or None
        ``ver_sw_release`` (``0xMMmmpptt``), None when absent.
    source : str
        File name for messages.
    """

    topics: dict[tuple[str, int], dict[str, np.ndarray]]
    params: dict[str, float] = field(default_factory=dict)
    changed: list[tuple[int, str, float]] = field(default_factory=list)
    version: int | None = None
    source: str = "px4"

    def get(self, name: str, multi_id: int = 0) -> dict[str, np.ndarray] | None:
        return self.topics.get((name, multi_id))

    def instances(self, name: str) -> list[int]:
        return sorted(m for (n, m) in self.topics if n == name)

    @property
    def version_text(self) -> str:
        v = self.version
        return "unknown" if v is None else f"v{v >> 24}.{(v >> 16) & 0xFF}.{(v >> 8) & 0xFF}"


def _u32(v: Any) -> int:
    return int(v) & 0xFFFFFFFF


def _last_nonzero(data: dict[str, np.ndarray] | None, key: str) -> int | None:
    if data is None or key not in data:
        return None
    vals = [_u32(v) for v in np.asarray(data[key]).ravel() if int(v) != 0]
    return vals[-1] if vals else None


def _primary_device(log: Px4Topics) -> tuple[int | None, str]:
    prime = log.params.get("CAL_MAG_PRIME")
    if prime is not None and int(prime) != 0:
        return _u32(prime), "CAL_MAG_PRIME"
    for topic, key in (("sensor_selection", "mag_device_id"),
                       ("sensors_status_mag", "device_id_primary"),
                       ("estimator_sensor_bias", "mag_device_id")):
        for inst in log.instances(topic):
            dev = _last_nonzero(log.get(topic, inst), key)
            if dev is not None:
                return dev, f"{topic}.{key}"
    return None, ""


def _instance_of(log: Px4Topics, topic: str, device_id: int | None) -> int | None:
    if device_id is None:
        return None
    for inst in log.instances(topic):
        d = log.get(topic, inst)
        if d is not None and "device_id" in d and any(
                _u32(v) == device_id for v in np.asarray(d["device_id"]).ravel()):
            return inst
    return None


def _cal_index(params: dict[str, float], device_id: int | None) -> int | None:
    if device_id is None:
        return None
    for n in range(4):
        v = params.get(f"CAL_MAG{n}_ID")
        if v is not None and _u32(v) == device_id:
            return n
    return None


def _onboard_chain(log: Px4Topics, n: int | None, external: bool | None, span_us: tuple[int, int]
                   ) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None,
                              dict[str, float], str, list[str]]:
    """``(R, S, OFF_gauss, params, reason_unknown, notes)`` of calibration slot ``n``."""
    p = log.params
    notes: list[str] = []
    if n is None:
        return None, None, None, {}, "no CAL_MAGn_ID matches the magnetometer's device id", notes
    pre = f"CAL_MAG{n}_"
    missing = [pre + f"{a}{k}" for k in ("OFF", "SCALE") for a in "XYZ" if pre + f"{a}{k}" not in p]
    if missing:
        return None, None, None, {}, f"{', '.join(missing)} not in the log's parameters", notes
    used: dict[str, float] = {}
    for k in ("OFF", "SCALE", "ODIAG", "COMP"):
        for a in "XYZ":
            if pre + f"{a}{k}" in p:
                used[pre + f"{a}{k}"] = float(p[pre + f"{a}{k}"])
    if not any(pre + f"{a}ODIAG" in p for a in "XYZ"):
        notes.append(f"{pre}*ODIAG not in the log (firmware without them): off-diagonals 0")
    off = np.array([used[pre + f"{a}OFF"] for a in "XYZ"])
    d = [used[pre + f"{a}SCALE"] for a in "XYZ"]
    xo, yo, zo = (used.get(pre + f"{a}ODIAG", 0.0) for a in "XYZ")
    S = np.array([[d[0], xo, yo], [xo, d[1], zo], [yo, zo, d[2]]])
    comp = [used.get(pre + f"{a}COMP", 0.0) for a in "XYZ"]
    if int(p.get("CAL_MAG_COMP_TYP", 0)) != 0 and any(c != 0.0 for c in comp):
        return None, None, None, used, (
            f"power compensation on (CAL_MAG_COMP_TYP {int(p['CAL_MAG_COMP_TYP'])}, {pre}*COMP "
            f"{comp}): the current/throttle it scales is not read"), notes
    rot_param = p.get(pre + "ROT")
    if external is None:
        external = rot_param is not None and int(rot_param) >= 0
    if external:
        if rot_param is None or int(rot_param) < 0:
            return None, None, None, used, f"{pre}ROT (external sensor's rotation) unknown", notes
        enum_name, enum_val = pre + "ROT", int(rot_param)
    else:
        if "SENS_BOARD_ROT" not in p:
            return None, None, None, used, "SENS_BOARD_ROT (internal sensor's rotation) unknown", \
                notes
        enum_name, enum_val = "SENS_BOARD_ROT", int(p["SENS_BOARD_ROT"])
    try:
        rot = px4_rotation(enum_val)
    except ValueError as exc:
        return None, None, None, used, f"{enum_name}: {exc}", notes
    used[enum_name] = float(enum_val)
    level = [float(p.get(f"SENS_BOARD_{a}_OFF", 0.0)) for a in "XYZ"]
    modern = log.version is not None and log.version >= _V1_12
    if external and not modern and any(level):
        if log.version is None:
            return None, None, None, used, (
                "firmware version unknown: whether SENS_BOARD_*_OFF applies to this external "
                "sensor cannot be told"), notes
        notes.append(f"PX4 {log.version_text}: SENS_BOARD_*_OFF not applied to external sensors")
    elif any(level):
        for a, v in zip("XYZ", level, strict=True):
            used[f"SENS_BOARD_{a}_OFF"] = v
        rot = _euler321(*level) @ rot
    names = set(used) | {pre + "ROT", "SENS_BOARD_ROT", "CAL_MAG_COMP_TYP"} | {
        f"SENS_BOARD_{a}_OFF" for a in "XYZ"}
    for t_us, name, value in log.changed:
        if name in names and span_us[0] <= t_us <= span_us[1] and float(value) != float(
                p.get(name, np.nan)):
            return None, None, None, used, (
                f"{name} changed to {value:g} during the log (t = {t_us * 1e-6:.1f} s)"), notes
    return rot, S, off, used, "", notes


def select_magnetometer(log: Px4Topics, *, mag_source: str = "auto",
                        mag_instance: int | None = None, axis_map: str | None = None,
                        min_raw_fraction: float = 0.5
                        ) -> tuple[np.ndarray, np.ndarray, MagInput, list[str]]:
    """Pick the magnetometer topic and instance (module docstring) and describe it.

    Returns
    -------
    t_s, field_body_nT, mag_input, conversions

    Raises
    ------
    RecordError
        No usable magnetometer topic, or an explicit choice that cannot be read.
    """
    src = log.source
    if mag_source not in ("auto", "vehicle_magnetometer", "sensor_mag"):
        raise RecordError(f"{src}: unknown mag_source '{mag_source}' "
                          "(auto, vehicle_magnetometer, sensor_mag)")
    user_map = None
    if axis_map is not None:
        try:
            user_map = axis_map_matrix(axis_map)
        except ValueError as exc:
            raise RecordError(f"{src}: {exc}") from exc
    modern = log.version is not None and log.version >= _V1_12
    dev, how = _primary_device(log)
    sm_inst = _instance_of(log, "sensor_mag", dev)
    vm_inst = _instance_of(log, "vehicle_magnetometer", dev)
    vm_all = log.instances("vehicle_magnetometer")
    if vm_inst is None and vm_all:
        first = log.get("vehicle_magnetometer", vm_all[0])
        if len(vm_all) == 1 and (first is None or "device_id" not in first):
            vm_inst = vm_all[0]  # old logs: one voted output, the primary's field
    notes: list[str] = []

    def count(topic: str, inst: int | None) -> int:
        d = None if inst is None else log.get(topic, inst)
        return 0 if d is None else len(d["timestamp"])

    if mag_source == "auto":
        n_raw, n_vm = count("sensor_mag", sm_inst), count("vehicle_magnetometer", vm_inst)
        if modern and n_raw >= max(2, min_raw_fraction * n_vm):
            topic, inst = "sensor_mag", sm_inst
        elif n_vm >= 2:
            topic, inst = "vehicle_magnetometer", vm_inst
            if n_raw and modern:
                notes.append(f"sensor_mag instance {sm_inst} has {n_raw} samples against "
                             f"{n_vm} of vehicle_magnetometer: the calibrated topic is used")
            elif n_raw:
                notes.append(f"PX4 {log.version_text}: sensor_mag is already calibrated by the "
                             "driver; vehicle_magnetometer is used")
        elif n_raw >= 2:
            topic, inst = "sensor_mag", sm_inst
        else:
            # no primary found or it is not logged: the first instance of what there is
            topic = "vehicle_magnetometer" if vm_all else "sensor_mag"
            cands = log.instances(topic)
            if not cands:
                raise RecordError(f"{src}: no vehicle_magnetometer or sensor_mag messages")
            inst = cands[0]
            if dev is not None:
                notes.append(f"primary magnetometer {dev} ({how}) not logged: {topic} "
                             f"instance {inst} used instead")
            else:
                notes.append(f"primary magnetometer not named in the log: {topic} instance "
                             f"{inst} used")
            dev, how = None, ""
    else:
        topic = mag_source
        inst = mag_instance if mag_instance is not None else (
            sm_inst if topic == "sensor_mag" else vm_inst)
        if inst is None:
            inst = 0
    if mag_instance is not None and mag_source == "auto" and mag_instance != inst:
        topic_data = log.get(topic, mag_instance)
        if topic_data is None:
            raise RecordError(f"{src}: no {topic} instance {mag_instance}")
        inst = mag_instance
    if inst is None:
        inst = 0
    data = log.get(topic, inst)
    if data is None or len(data["timestamp"]) < 2:
        raise RecordError(f"{src}: no {topic} (instance {inst}) messages")
    cols = ["x", "y", "z"] if topic == "sensor_mag" else [f"magnetometer_ga[{i}]" for i in range(3)]
    missing = [c for c in cols if c not in data]
    if missing:
        raise RecordError(f"{src}: {topic} lacks field(s) {', '.join(missing)}")
    # the device this instance is, its calibration slot and whether it is external
    this_dev = _last_nonzero(data, "device_id")
    if this_dev is None and topic == "vehicle_magnetometer" and inst == vm_inst:
        this_dev = dev
    primary = how if (dev is not None and this_dev == dev) else ""
    if dev is not None and this_dev is not None and this_dev != dev:
        notes.append(f"{topic} instance {inst} is device {this_dev}, not the primary {dev} "
                     f"({how})")
    ext = None
    sm_of_dev = _instance_of(log, "sensor_mag", this_dev)
    if sm_of_dev is not None:
        sm = log.get("sensor_mag", sm_of_dev)
        if sm is not None and "is_external" in sm:
            ext = bool(np.asarray(sm["is_external"]).ravel()[-1])
    n = _cal_index(log.params, this_dev)
    t_us = data["timestamp"].astype(np.int64)
    rot, S, off, used, reason, chain_notes = _onboard_chain(log, n, ext, (int(t_us[0]),
                                                                           int(t_us[-1])))
    notes += chain_notes
    if ext is None and n is not None and f"CAL_MAG{n}_ROT" in log.params:
        ext = int(log.params[f"CAL_MAG{n}_ROT"]) >= 0
    fld = np.column_stack([data[c].astype(float) for c in cols]) * GAUSS_TO_NT
    conversions: list[str] = []
    raw_topic = topic == "sensor_mag" and modern
    base: dict[str, Any] = dict(autopilot="px4", topic=topic, instance=int(inst), index=n,
                                device_id=this_dev, external=ext, primary=primary, params=used)
    if topic == "sensor_mag":
        r_sb = user_map if user_map is not None else rot
        if r_sb is None:
            raise RecordError(f"{src}: mag_source='sensor_mag' needs axis_map (sensor → body "
                              f"FRD): the sensor's rotation is not known from the log ({reason})")
        fld = fld @ r_sb.T
        conversions.append(f"sensor_mag instance {inst} gauss × 1e5 → nT, sensor → body "
                           f"{'axis map' if user_map is not None else 'rotation'} "
                           f"{np.round(r_sb, 6).tolist()}")
        if raw_topic:
            mi = MagInput(state=RAW, sensor_to_body=r_sb, notes=tuple(notes), **base)
        elif S is not None and off is not None and rot is not None:
            # v1.11 and earlier: sensor_mag = S (raw − OFF), still in sensor axes
            mi = _applied(base, r_sb, S, off, notes)
        else:
            mi = MagInput(state=UNKNOWN, reason=(
                f"PX4 {log.version_text} calibrates sensor_mag in the driver and {reason}"
                if reason else f"PX4 {log.version_text}: whether sensor_mag is raw is not known"),
                notes=tuple(notes), **base)
    else:
        conversions.append(f"vehicle_magnetometer instance {inst} gauss × 1e5 → nT (body frame, "
                           "PX4 calibration applied)")
        if S is not None and off is not None and rot is not None:
            mi = _applied(base, rot, S, off, notes)
        else:
            mi = MagInput(state=UNKNOWN, reason=f"vehicle_magnetometer is calibrated on board "
                          f"and {reason}", notes=tuple(notes), **base)
        if user_map is not None:
            fld = fld @ user_map.T
            conversions.append(f"axis map {user_map.tolist()} applied")
            mi = mi.with_axis_map(user_map)
    return t_us.astype(float) * 1e-6, fld, mi, conversions


def _applied(base: dict[str, Any], rot: np.ndarray, S: np.ndarray, off_gauss: np.ndarray,
             notes: list[str]) -> MagInput:
    """PX4's ``c = R S (raw_s − OFF)`` as ``raw_b = R raw_s = (I + A₀) c + p₀``."""
    w0 = rot @ S @ rot.T
    return MagInput(state=APPLIED, onboard_A=np.linalg.inv(w0) - np.eye(3),
                    onboard_p_nT=rot @ off_gauss * GAUSS_TO_NT, sensor_to_body=rot,
                    notes=tuple(notes), **base)


def read_px4(
    path: str | Path,
    *,
    mag_source: str = "auto",
    mag_instance: int | None = None,
    axis_map: str | None = None,
    yaw_rate_source: str = "gyro",
) -> FlightRecord:
    """Read a PX4 ULog file into a canonical record.

    Parameters
    ----------
    path : path
        The ``.ulg`` file.
    mag_source : {"auto", "vehicle_magnetometer", "sensor_mag"}
        ``auto`` (default): the primary magnetometer, raw when logged (module docstring).
        ``vehicle_magnetometer``: the calibrated body-frame field; ``sensor_mag``: the sensor
        topic rotated with the log's rotation parameters or ``axis_map``.
    mag_instance : int, optional
        ``multi_id`` of the magnetometer topic (default: the primary's).
    axis_map : str, optional
        Sensor → body map for ``sensor_mag`` (replaces the rotation from the parameters);
        for ``vehicle_magnetometer`` applied on top.
    yaw_rate_source : {"gyro", "attitude"}
        Heading rate from body rates or from differencing the attitude yaw.

    Raises
    ------
    RecordError
        Unreadable/corrupt file or missing topics.
    """
    path = Path(path)
    if not path.exists():
        raise RecordError(f"{path}: no such file")
    if mag_source not in ("auto", "vehicle_magnetometer", "sensor_mag"):
        raise RecordError(f"{path}: unknown mag_source '{mag_source}' "
                          "(auto, vehicle_magnetometer, sensor_mag)")
    with open(path, "rb") as fh:
        magic = fh.read(7)
    if magic != b"ULog\x01\x12\x35":
        raise RecordError(f"{path}: not a ULog file (bad magic bytes)")
    from pyulog import ULog

    try:
        ulog = ULog(str(path), _TOPICS, True)
    except Exception as exc:
        raise RecordError(
            f"{path}: cannot be parsed as ULog ({type(exc).__name__}: {exc})"
        ) from exc
    ver = ulog.msg_info_dict.get("ver_sw_release")
    log = Px4Topics(
        topics={(d.name, d.multi_id): d.data for d in ulog.data_list},
        params=dict(ulog.initial_parameters),
        changed=[(int(t), str(n), float(v)) for t, n, v in ulog.changed_parameters],
        version=int(ver) if ver else None,
        source=str(path),
    )
    return read_px4_topics(log, mag_source=mag_source, mag_instance=mag_instance,
                           axis_map=axis_map, yaw_rate_source=yaw_rate_source)


def read_px4_topics(
    log: Px4Topics,
    *,
    mag_source: str = "auto",
    mag_instance: int | None = None,
    axis_map: str | None = None,
    yaw_rate_source: str = "gyro",
) -> FlightRecord:
    """:func:`read_px4` on already parsed topics (:class:`Px4Topics`)."""
    path = log.source
    meta: dict[str, Any] = {"source": str(path), "source_format": "px4-ulog",
                            "px4_version": log.version_text}
    t_mag, field_nT, mag_in, conversions = select_magnetometer(
        log, mag_source=mag_source, mag_instance=mag_instance, axis_map=axis_map)
    meta[META_KEY] = mag_in.to_dict()
    meta["calibration_applied_by_px4"] = mag_in.calibrated_on_board

    att = log.get("vehicle_attitude")
    if att is None or len(att["timestamp"]) < 2:
        raise RecordError(f"{path}: no vehicle_attitude messages")
    from scipy.spatial.transform import Rotation

    q = np.column_stack([att[f"q[{i}]"] for i in (1, 2, 3, 0)]).astype(float)  # scipy: x,y,z,w
    good = np.isfinite(q).all(axis=1) & (np.linalg.norm(q, axis=1) > 0.5)
    meta["dropped_attitude_rows"] = int((~good).sum())
    t_att = att["timestamp"][good].astype(float) * 1e-6
    eul = Rotation.from_quat(q[good]).as_euler("ZYX")
    conversions.append("vehicle_attitude quaternion (w,x,y,z, body→NED) → ZYX Euler")

    gyro = log.get("vehicle_angular_velocity")
    gyro_cols = [f"xyz[{i}]" for i in range(3)]
    if gyro is None:
        gyro = log.get("sensor_combined")
        gyro_cols = [f"gyro_rad[{i}]" for i in range(3)]
    t_gyro = w_b = None
    src = yaw_rate_source
    if gyro is not None and all(c in gyro for c in gyro_cols):
        t_gyro = gyro["timestamp"].astype(float) * 1e-6
        w_b = np.column_stack([gyro[c] for c in gyro_cols]).astype(float)
    elif src == "gyro":
        src = "attitude"
        meta["yaw_rate_fallback"] = "no body-rate topic: heading rate from attitude yaw differences"

    pos_kw: dict[str, Any] = {}
    utc = None
    gps = log.get("vehicle_gps_position")
    if gps is not None and len(gps["timestamp"]) >= 2:
        fix = gps.get("fix_type", np.full(len(gps["timestamp"]), 3)) >= 3
        if fix.sum() >= 2:
            tg = gps["timestamp"][fix].astype(float) * 1e-6
            alt_key = "alt_ellipsoid" if "alt_ellipsoid" in gps else "alt"
            pos_kw = dict(
                t_pos_s=tg,
                lat_deg=gps["lat"][fix].astype(float) * 1e-7,
                lon_deg=gps["lon"][fix].astype(float) * 1e-7,
                alt_m=gps[alt_key][fix].astype(float) * 1e-3,
            )
            meta["alt_reference"] = "WGS84 ellipsoid" if alt_key == "alt_ellipsoid" else "MSL"
            if "time_utc_usec" in gps:
                tu = gps["time_utc_usec"][fix].astype(float) * 1e-6
                ok = tu > 1e9
                if ok.any():
                    utc = (tg[ok], tu[ok])
    df, notes = assemble_on_mag_stamps(
        t_mag,
        field_nT,
        t_att_s=t_att,
        yaw_rad=eul[:, 0],
        pitch_rad=eul[:, 1],
        roll_rad=eul[:, 2],
        t_gyro_s=t_gyro,
        gyro_body_rad_s=w_b,
        utc_epoch_s=utc,
        yaw_rate_source=src,
        **pos_kw,
    )
    meta.update(notes)
    meta["conversions"] = conversions
    meta["px4_mag_params"] = {
        k: float(v) for k, v in log.params.items() if k.startswith("CAL_MAG")
    }
    return FlightRecord(df, meta)
