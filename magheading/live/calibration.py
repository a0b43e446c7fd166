"""Calibration out, on request only: PARAM_SET, read-back, rollback file.

:class:`CalibrationPusher` is a small state machine driven by the live loop (so the stream keeps
being processed while parameters change): it writes the previous values to the rollback file
*before* anything is sent, sends the new compass parameters with PARAM_SET, waits for each
echo, reads every one back with PARAM_REQUEST_READ and compares it with what was sent (float32).
When a value does not come back as sent, or the autopilot stops answering, the previous values
are sent again (rollback) and the push is reported failed.  While parameters change on board
the magnetometer rows are blanked (predict only), since the autopilot applies each value as it
arrives.

The parameters come from the estimated Poisson coefficients through
:func:`magheading.calibration_export.to_ardupilot` / ``to_px4`` (symmetric part; the rotation
that a symmetric matrix cannot hold is reported there).  The rollback file is an ArduPilot
``.param`` file or a QGroundControl ``.params`` file (PX4); ``magheading live --rollback FILE``
sends it back.
"""

from __future__ import annotations

import enum
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..calibration_export import ParamFormat, to_ardupilot, to_px4, write_param_file
from ..estimation.layout import INDUCED, PERMANENT
from .source import Autopilot, CalibrationUndo, calibration_undo_from_parameters

__all__ = ["PushSettings", "PushPhase", "PushResult", "CalibrationPusher",
           "calibration_parameters", "read_param_file"]

MAV_PARAM_TYPE_REAL32 = 9


@dataclass(frozen=True)
class PushSettings:
    """When and how the calibration is pushed (only with ``--push-calibration``).

    Attributes
    ----------
    rollback_path : Path
        Where the previous values are saved before anything is sent.
    after_healthy_s : float
        The estimate must have been healthy this long (sample time) and past the start window, s.
    max_induced_sigma : float
        Largest σ of the induced coefficients a…k.
    max_permanent_sigma_nT : float
        Largest σ of the permanent field P, Q, R, nT.
    timeout_s : float
        Wait for one answer, s (``retries`` attempts).
    retries : int
    blank_s : float
        Magnetometer rows blanked after the push ends (messages calibrated on board with the
        old values still in flight), s of sample time.
    """

    rollback_path: Path
    after_healthy_s: float = 60.0
    max_induced_sigma: float = 0.02
    max_permanent_sigma_nT: float = 300.0
    timeout_s: float = 1.0
    retries: int = 3
    blank_s: float = 0.5

    def __post_init__(self) -> None:
        object.__setattr__(self, "rollback_path", Path(self.rollback_path))
        if not (self.after_healthy_s >= 0 and self.max_induced_sigma > 0
                and self.max_permanent_sigma_nT > 0 and self.timeout_s > 0
                and self.retries >= 1 and self.blank_s >= 0):
            raise ValueError("PushSettings: non-negative times, positive limits, retries >= 1")


class PushPhase(str, enum.Enum):
    """States of a push."""

    IDLE = "idle"
    SETTING = "setting"
    READING = "reading"
    ROLLING_BACK = "rolling-back"
    DONE = "done"
    FAILED = "failed"


@dataclass(frozen=True)
class PushResult:
    """Outcome of a push: ``ok``, the values written and read back, a message."""

    ok: bool
    written: dict[str, float]
    read_back: dict[str, float]
    previous: dict[str, float]
    rollback_path: Path
    message: str


def calibration_parameters(autopilot: Autopilot, index: int, x: np.ndarray) -> dict[str, float]:
    """Compass parameters from an estimate ``x`` (engine units) for the autopilot."""
    A = np.asarray(x[INDUCED], float).reshape(3, 3)
    p = np.asarray(x[PERMANENT], float)
    if Autopilot(autopilot) is Autopilot.ARDUPILOT:
        return to_ardupilot(A, p, compass_index=index)
    return to_px4(A, p, mag_index=index)


def read_param_file(path: str | Path) -> dict[str, float]:
    """Parameters of an ArduPilot ``NAME,VALUE`` or QGroundControl tab-separated file."""
    out: dict[str, float] = {}
    p = Path(path)
    if not p.exists():
        raise ValueError(f"{p}: no such parameter file")
    for n, line in enumerate(p.read_text().splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split("\t") if "\t" in s else s.replace(",", " ").split()
        try:
            if len(parts) >= 5:
                out[parts[2]] = float(parts[3])
            elif len(parts) == 2:
                out[parts[0]] = float(parts[1])
            else:
                raise ValueError
        except ValueError:
            raise ValueError(f"{p}:{n}: not 'NAME,VALUE' nor 'sys comp NAME VALUE TYPE'") from None
    return out


def _f32(v: float) -> float:
    return float(np.float32(v))


class CalibrationPusher:
    """Push state machine (see the module docstring).

    Parameters
    ----------
    conn : pymavlink connection
    target : (int, int)
        System and component of the autopilot.
    autopilot : Autopilot
    index : int
        Compass (ArduPilot 1–3) or ``CAL_MAGn`` index (PX4).
    settings : PushSettings
    clock : callable
    """

    def __init__(self, conn: Any, target: tuple[int, int], autopilot: Autopilot, index: int,
                 settings: PushSettings, clock: Callable[[], float] = time.monotonic) -> None:
        self.conn = conn
        self.target = target
        self.autopilot = Autopilot(autopilot)
        self.index = index
        self.settings = settings
        self._clock = clock
        self.phase = PushPhase.IDLE
        self.result: PushResult | None = None
        self._new: dict[str, float] = {}
        self._prev: dict[str, float] = {}
        self._got: dict[str, float] = {}
        self._deadline = math.inf
        self._tries = 0
        #: The live loop switched its calibration undo to :meth:`undo_after`.
        self.applied = False

    @property
    def active(self) -> bool:
        return self.phase in (PushPhase.SETTING, PushPhase.READING, PushPhase.ROLLING_BACK)

    def start(self, new: dict[str, float], previous: dict[str, float]) -> None:
        """Save the rollback file, then send the new values."""
        missing = [k for k in new if k not in previous]
        if missing:
            raise ValueError(f"previous values unknown for {missing}: not pushing without a "
                             "rollback")
        fmt = ParamFormat.ARDUPILOT if self.autopilot is Autopilot.ARDUPILOT else ParamFormat.QGC
        write_param_file({k: previous[k] for k in new}, self.settings.rollback_path, fmt)
        self._new = {k: _f32(v) for k, v in new.items()}
        self._prev = {k: previous[k] for k in new}
        self._enter(PushPhase.SETTING)

    def _enter(self, phase: PushPhase) -> None:
        self.phase = phase
        self._got = {}
        self._tries = 0
        self._send_pending()

    def _values(self) -> dict[str, float]:
        return self._prev if self.phase is PushPhase.ROLLING_BACK else self._new

    def _send_pending(self) -> None:
        vals = self._values()
        for name, v in vals.items():
            if name in self._got:
                continue
            if self.phase is PushPhase.READING:
                self.conn.mav.param_request_read_send(self.target[0], self.target[1],
                                                      name.encode("ascii"), -1)
            else:
                self.conn.mav.param_set_send(self.target[0], self.target[1],
                                             name.encode("ascii"), float(v),
                                             MAV_PARAM_TYPE_REAL32)
        self._tries += 1
        self._deadline = self._clock() + self.settings.timeout_s

    def on_param_value(self, name: str, value: float) -> None:
        """Feed a PARAM_VALUE received by the live loop."""
        if self.active and name in self._values():
            self._got[name] = float(value)
            self._advance()

    def tick(self) -> None:
        """Retries and timeouts (call regularly)."""
        if not self.active or self._clock() < self._deadline:
            return
        if self._tries < self.settings.retries:
            self._send_pending()
            return
        missing = sorted(set(self._values()) - set(self._got))
        if self.phase is PushPhase.ROLLING_BACK:
            self._finish(False, f"rollback unconfirmed for {missing}: load "
                                f"{self.settings.rollback_path} by hand")
        else:
            self._rollback(f"no answer for {missing}")

    def _advance(self) -> None:
        vals = self._values()
        if set(self._got) != set(vals):
            return
        if self.phase is PushPhase.SETTING:
            self._enter(PushPhase.READING)
        elif self.phase is PushPhase.READING:
            bad = [k for k, v in self._new.items()
                   if not math.isclose(self._got[k], v, rel_tol=1e-6, abs_tol=1e-9)]
            if bad:
                self._rollback(f"read back differs for {bad}")
            else:
                self._finish(True, f"{len(self._new)} parameters written and read back")
        elif self.phase is PushPhase.ROLLING_BACK:
            self._finish(False, self._reason + "; previous values restored")

    def _rollback(self, reason: str) -> None:
        self._reason = reason
        self._read_back = dict(self._got)
        self._enter(PushPhase.ROLLING_BACK)

    def _finish(self, ok: bool, message: str) -> None:
        self.phase = PushPhase.DONE if ok else PushPhase.FAILED
        rb = dict(self._got) if ok else getattr(self, "_read_back", {})
        self.result = PushResult(ok, dict(self._new), rb, dict(self._prev),
                                 self.settings.rollback_path, message)

    def undo_after(self) -> CalibrationUndo:
        """The on-board calibration in force after the push (read-back or previous values)."""
        assert self.result is not None
        vals = dict(self._prev)
        if self.result.ok:
            vals.update(self.result.read_back)
        return calibration_undo_from_parameters(self.autopilot, vals, self.index)


def push_parameters_now(conn: Any, target: tuple[int, int], autopilot: Autopilot,
                        values: dict[str, float], rollback_path: str | Path, *,
                        timeout_s: float = 1.0, retries: int = 3,
                        clock: Callable[[], float] = time.monotonic) -> PushResult:
    """Write parameters now (e.g. a rollback file), with read-back and their own rollback file.

    The current values are read first and saved to ``rollback_path``; the call returns when the
    push has been verified or rolled back.

    Raises
    ------
    ValueError
        A parameter the autopilot does not answer for (nothing is written then).
    """
    from .source import read_parameters

    current = read_parameters(conn, target, list(values), timeout_s=timeout_s, retries=retries,
                              clock=clock)
    missing = sorted(set(values) - set(current))
    if missing:
        raise ValueError(f"the autopilot does not answer for {missing}: nothing written")
    index = 1 if Autopilot(autopilot) is Autopilot.ARDUPILOT else 0
    pusher = CalibrationPusher(conn, target, autopilot, index,
                               PushSettings(Path(rollback_path), timeout_s=timeout_s,
                                            retries=retries), clock)
    pusher.start(values, current)
    while pusher.active:
        msg = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.05)
        if msg is not None:
            pid = msg.param_id
            name = (pid.decode("ascii", "replace") if isinstance(pid, bytes) else str(pid))
            pusher.on_param_value(name.rstrip("\x00"), float(msg.param_value))
        pusher.tick()
    assert pusher.result is not None
    return pusher.result


__all__.append("push_parameters_now")
