"""What the autopilot had already done to a log's magnetometer, and how an export undoes it.

A calibration exported as autopilot parameters must describe the magnetometer **as the sensor
delivers it** (raw), because that is what the autopilot applies its parameters to.  Autopilot
logs often hold the field *after* the on-board correction instead: PX4's
``vehicle_magnetometer`` is ``R·S·(raw − OFF)``; ArduPilot's ``MAG`` is
``M·(s·(raw + OFS)) + MO``.  The readers (:mod:`magheading.io.px4`, :mod:`magheading.io.ardupilot`)
describe what they delivered in ``record.meta["mag_input"]`` (:class:`MagInput`):

``state = "raw"``
    The record holds the raw field in body axes (PX4 ``sensor_mag`` rotated by the sensor→body
    matrix, or ArduPilot's ``MAG`` with the logged correction undone).  Coefficients fitted on it
    are exported as they are.
``state = "applied"``
    The record holds the on-board corrected field ``c`` and the correction's parameters are
    known.  The correction is carried as its Poisson equivalent ``raw_b = (I + A₀) c + p₀``
    (body axes, nT); a new fit ``c = (I + A) B + p`` composes exactly into
    ``raw_b = (I + A_tot) B + p_tot`` with ``I + A_tot = (I + A₀)(I + A)`` and
    ``p_tot = (I + A₀) p + p₀`` (:meth:`MagInput.to_raw`): the exported parameters are the full
    ones relative to raw.
``state = "unknown"``
    The record holds a corrected field whose parameters are not in the log (or changed during
    it, or include a term the log does not give).  Heading estimation on it is fine, and so is a
    JSON calibration for ``estimate --calibration`` on logs read the same way, but autopilot
    parameters cannot be computed: :func:`magheading.calibrate.export_calibration` refuses them
    and says why (:attr:`MagInput.reason`).

A record without ``mag_input`` (canonical tables, SGL, BROAD) is taken as raw.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["META_KEY", "RAW", "APPLIED", "UNKNOWN", "MagInput", "mag_input_of"]

#: Key of :class:`MagInput` (as a dict) in ``FlightRecord.meta``.
META_KEY = "mag_input"
RAW = "raw"
APPLIED = "applied"
UNKNOWN = "unknown"
_STATES = (RAW, APPLIED, UNKNOWN)


def _mat(v: Any) -> NDArray | None:
    return None if v is None else np.asarray(v, float).reshape(3, 3)


def _vec(v: Any) -> NDArray | None:
    return None if v is None else np.asarray(v, float).reshape(3)


@dataclass(frozen=True)
class MagInput:
    """The magnetometer a reader delivered and the on-board correction already in it.

    Attributes
    ----------
    autopilot : {"px4", "ardupilot"}
    topic : str
        ``sensor_mag``, ``vehicle_magnetometer`` (PX4) or ``MAG`` (ArduPilot).
    instance : int
        ULog ``multi_id`` / DataFlash compass instance.
    state : {"raw", "applied", "unknown"}
        See the module docstring.
    index : int or None
        Calibration slot the exported parameters belong to: PX4 ``n`` of ``CAL_MAGn_*``,
        ArduPilot compass 1–3 (``COMPASS_OFS``, ``COMPASS_OFS2`` …); None when unknown.
    device_id : int or None
        The sensor's device id (PX4).
    external : bool or None
    primary : str
        Which magnetometer the autopilot used and how that was found (e.g. ``"CAL_MAG_PRIME"``);
        empty when not determined.
    onboard_A, onboard_p_nT : ndarray or None
        Poisson equivalent of the on-board correction (``state="applied"``):
        ``raw_b = (I + A₀) c + p₀`` in body axes, nT.
    sensor_to_body : ndarray (3, 3) or None
        PX4: the rotation the autopilot applies after its correction (``CAL_MAGn_ROT`` or the
        board rotation with ``SENS_BOARD_*_OFF``); the export writes its parameters in sensor
        axes with it.
    params : dict
        The on-board calibration parameters read from the log.
    reason : str
        Why the state is ``unknown``.
    notes : tuple of str
        Assumptions made (e.g. a missing off-diagonal taken as 0).
    """

    autopilot: str
    topic: str
    instance: int
    state: str
    index: int | None = None
    device_id: int | None = None
    external: bool | None = None
    primary: str = ""
    onboard_A: NDArray | None = None
    onboard_p_nT: NDArray | None = None
    sensor_to_body: NDArray | None = None
    params: dict[str, float] = field(default_factory=dict)
    reason: str = ""
    notes: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.state not in _STATES:
            raise ValueError(f"MagInput.state must be one of {_STATES}, got {self.state!r}")
        if self.state == APPLIED and (self.onboard_A is None or self.onboard_p_nT is None):
            raise ValueError("MagInput in state 'applied' needs onboard_A and onboard_p_nT")
        object.__setattr__(self, "onboard_A", _mat(self.onboard_A))
        object.__setattr__(self, "onboard_p_nT", _vec(self.onboard_p_nT))
        object.__setattr__(self, "sensor_to_body", _mat(self.sensor_to_body))

    # ------------------------------------------------------------------ the composition
    @property
    def exportable(self) -> bool:
        """Whether autopilot parameters relative to raw can be computed from this input."""
        return self.state != UNKNOWN

    @property
    def calibrated_on_board(self) -> bool:
        """The record holds a field the autopilot had already corrected."""
        return self.state != RAW

    def to_raw(self, A: ArrayLike, p_nT: ArrayLike) -> tuple[NDArray, NDArray]:
        """Coefficients fitted on the record → coefficients relative to the raw field (body).

        Raises
        ------
        ValueError
            ``state == "unknown"`` (the message is :attr:`reason`).
        """
        a = np.asarray(A, float)
        p = np.asarray(p_nT, float)
        if self.state == UNKNOWN:
            raise ValueError(self.reason or "the on-board calibration of this log is unknown")
        if self.state == RAW:
            return a.copy(), p.copy()
        m0 = np.eye(3) + self.onboard_A  # type: ignore[operator]
        return m0 @ (np.eye(3) + a) - np.eye(3), m0 @ p + self.onboard_p_nT

    def raw_field(self, mag_nT: ArrayLike) -> NDArray:
        """The raw body-axis field ``(I + A₀) c + p₀`` of the record's samples ``c`` (N, 3)."""
        c = np.asarray(mag_nT, float)
        if self.state == UNKNOWN:
            raise ValueError(self.reason or "the on-board calibration of this log is unknown")
        if self.state == RAW:
            return c.copy()
        return c @ (np.eye(3) + self.onboard_A).T + self.onboard_p_nT  # type: ignore[operator]

    def with_axis_map(self, m_bs: ArrayLike) -> MagInput:
        """The same input after a further sensor→body map ``M`` applied to the record's field.

        The fit then sees ``M c``; ``raw_b = (I + A₀) Mᵀ (M c) + p₀``.  For a raw input the
        map becomes part of the on-board chain (``A₀ = Mᵀ − I``, ``p₀ = 0``).
        """
        m = np.asarray(m_bs, float)
        if np.allclose(m, np.eye(3)) or self.state == UNKNOWN:
            return self
        a0 = np.zeros((3, 3)) if self.onboard_A is None else self.onboard_A
        p0 = np.zeros(3) if self.onboard_p_nT is None else self.onboard_p_nT
        return MagInput(**{**self._fields(), "state": APPLIED,
                           "onboard_A": (np.eye(3) + a0) @ m.T - np.eye(3),
                           "onboard_p_nT": p0,
                           "notes": (*self.notes, f"axis map {m.tolist()} applied on top")})

    # ------------------------------------------------------------------ text and (de)serialization
    def describe(self) -> str:
        """One line for a summary: which topic/instance and whether it was raw or calibrated."""
        who = {"px4": "PX4", "ardupilot": "ArduPilot"}.get(self.autopilot, self.autopilot)
        src = f"{who} {self.topic} instance {self.instance}"
        if self.device_id is not None:
            src += f" (device {self.device_id}"
            if self.index is not None:
                src += f", CAL_MAG{self.index}" if self.autopilot == "px4" else ""
            src += ", external" if self.external else ", internal" if self.external is False \
                else ""
            src += ")"
        elif self.index is not None and self.autopilot == "ardupilot":
            src += f" (compass {self.index})"
        if self.primary:
            src += f", primary by {self.primary}"
        if self.state == RAW:
            what = "raw" + (" (on-board calibration undone with the logged parameters)"
                            if self.autopilot == "ardupilot" else "")
        elif self.state == APPLIED:
            what = ("already calibrated on board; the export is composed with the log's "
                    f"{', '.join(self._param_families())} values")
        else:
            what = f"already calibrated on board with UNKNOWN parameters ({self.reason})"
        return f"{src}: {what}"

    def _param_families(self) -> list[str]:
        fams: list[str] = []
        for k in self.params:
            fam = k.rsplit("_", 1)[0] + "_*" if self.autopilot == "px4" else \
                k.rstrip("0123456789XYZ_") + "*"
            if fam not in fams:
                fams.append(fam)
        return fams or ["on-board"]

    def _fields(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (matrices as nested lists)."""
        d = self._fields()
        for k in ("onboard_A", "onboard_p_nT", "sensor_to_body"):
            d[k] = None if d[k] is None else np.asarray(d[k]).tolist()
        d["params"] = {k: float(v) for k, v in self.params.items()}
        d["notes"] = list(self.notes)
        d["summary"] = self.describe()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> MagInput:
        """Inverse of :meth:`to_dict` (unknown keys such as ``summary`` are ignored)."""
        kw = {k: d[k] for k in cls.__dataclass_fields__ if k in d}
        kw["notes"] = tuple(kw.get("notes", ()))
        kw["params"] = dict(kw.get("params", {}))
        return cls(**kw)


def mag_input_of(meta: dict[str, Any]) -> MagInput | None:
    """The :class:`MagInput` a reader stored in a record's metadata, or None."""
    d = meta.get(META_KEY)
    if d is None:
        return None
    if isinstance(d, MagInput):
        return d
    return MagInput.from_dict(d)
