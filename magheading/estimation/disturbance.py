"""External magnetic disturbances: a magnet near the vehicle, not on it (SPEC §4).

An own-field change (payload release) and an external disturbance (a steel hangar door, a
magnet in the room) both make the measured field disagree with the field model.  They differ in
which frame the disagreement lives in:

* an own-field change is fixed to the vehicle: the residual ``r = z − h(x̂)`` stays constant in
  body axes while the vehicle turns;
* an external source is fixed in the world: the residual rotated into the navigation frame,
  ``C_nb r``, stays (roughly) constant while its body-axes components swing with the attitude.

:class:`DisturbanceMonitor` keeps a short window of residuals and flags a sample as *disturbed*
when (1) the field corrected with the current coefficients disagrees with the model in modulus
or inclination beyond ``n_sigma`` and (2) over the window the residual varies more in body axes
than in the navigation frame while the attitude has swept at least ``min_rotation_deg``.
Flagged measurements are rejected (prediction only), so they are not re-identified as a change
of the carrier's own field.  Without enough rotation the two cannot be told apart and nothing is
flagged (the change detectors then see it).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from ..frames import dcm_body_to_nav, wrap_angle
from .inputs import FilterInputs
from .layout import FIELD, HEADING, INCLINATION, INDUCED, PERMANENT, StateLayout

__all__ = ["DisturbanceConfig", "DisturbanceMonitor", "field_disagreement"]


@dataclass(frozen=True)
class DisturbanceConfig:
    """Tuning of the disturbance monitor.

    Parameters
    ----------
    window_s : float
        Length of the residual window, s.
    n_sigma : float
        Modulus/inclination disagreement threshold in σ.
    field_sigma_nT : float
        σ of the corrected field modulus about the model, nT.
    inclination_sigma_deg : float
        σ of the corrected field inclination about the model, degrees.
    min_rotation_deg : float
        Attitude swept in the window needed to tell body-fixed from world-fixed residuals.
    ratio : float
        Body-axes spread must exceed ``ratio`` × navigation-frame spread.
    """

    window_s: float = 3.0
    n_sigma: float = 5.0
    field_sigma_nT: float = 60.0
    inclination_sigma_deg: float = 0.15
    min_rotation_deg: float = 20.0
    ratio: float = 2.0

    def __post_init__(self) -> None:
        for name in ("window_s", "n_sigma", "field_sigma_nT", "inclination_sigma_deg",
                     "min_rotation_deg", "ratio"):
            if not getattr(self, name) > 0:
                raise ValueError(f"DisturbanceConfig.{name} must be > 0")


def field_disagreement(
    z_nT: np.ndarray, x: np.ndarray, pitch: float, roll: float
) -> tuple[float, float, np.ndarray]:
    """Modulus and inclination of the field corrected with the coefficients of ``x``.

    Returns
    -------
    d_field_nT : float
        ``|c| − T`` with ``c = (I+A)⁻¹ (z − p)``.
    d_inclination_rad : float
        Inclination of ``c`` (levelled with pitch/roll) minus the state inclination.
    residual_nav_nT : ndarray (3,)
        ``c`` minus the model field, in the navigation (magnetic) frame.
    """
    A = x[INDUCED].reshape(3, 3)
    c = np.linalg.solve(np.eye(3) + A, z_nT - x[PERMANENT])
    cn = dcm_body_to_nav(x[HEADING], pitch, roll) @ c
    tot = float(np.linalg.norm(cn))
    inc = float(np.arctan2(cn[2], np.hypot(cn[0], cn[1])))
    model = x[FIELD] * np.array([np.cos(x[INCLINATION]), 0.0, np.sin(x[INCLINATION])])
    return tot - x[FIELD], float(wrap_angle(inc - x[INCLINATION])), cn - model


class DisturbanceMonitor:
    """Causal external-disturbance flag over a stream of samples (see module docstring).

    Parameters
    ----------
    inputs : FilterInputs
    layout : StateLayout
    config : DisturbanceConfig, optional
    """

    def __init__(self, inputs: FilterInputs, layout: StateLayout,
                 config: DisturbanceConfig | None = None) -> None:
        self.inputs = inputs
        self.layout = layout
        self.config = config or DisturbanceConfig()
        dt = inputs.dt_s[1:]
        dt_med = float(np.median(dt[dt > 0])) if np.any(dt > 0) else 1.0
        self._m = max(3, int(round(self.config.window_s / dt_med)))
        self._buf: deque[tuple[np.ndarray, np.ndarray, np.ndarray]] = deque(maxlen=self._m)

    def rearm(self, k: int) -> None:
        """Forget the window (after the coefficients were changed by a declared event)."""
        self._buf.clear()

    def check(self, k: int, x: np.ndarray) -> bool:
        """True when sample ``k`` looks like an external disturbance given estimate ``x``."""
        inp = self.inputs
        z = inp.mag_nT[k]
        if not np.all(np.isfinite(z)):
            return False
        cfg = self.config
        pitch, roll = float(inp.pitch_rad[k]), float(inp.roll_rad[k])
        d_f, d_i, r_nav = field_disagreement(z, x, pitch, roll)
        cnb = dcm_body_to_nav(x[HEADING], pitch, roll)
        r_body = cnb.T @ r_nav
        att = np.array([x[HEADING], pitch, roll])
        self._buf.append((r_body, r_nav, att))
        score = np.hypot(d_f / cfg.field_sigma_nT, d_i / np.radians(cfg.inclination_sigma_deg))
        if score < cfg.n_sigma:
            return False
        return self.world_fixed()

    def world_fixed(self) -> bool:
        """True when the residuals of the current window are world-fixed, not body-fixed.

        The window must be full and the attitude must have swept ``min_rotation_deg``; then the
        residual must vary more in body axes than in the navigation frame (by ``ratio``).  Used
        by the change filters to veto a declaration that an external source explains better.
        """
        cfg = self.config
        if len(self._buf) < self._m:
            return False
        rb = np.array([b[0] for b in self._buf])
        rn = np.array([b[1] for b in self._buf])
        at = np.array([b[2] for b in self._buf])
        sweep = np.degrees(np.max(np.abs(wrap_angle(at - at[-1])), axis=0)).max()
        if sweep < cfg.min_rotation_deg:
            return False
        spread_b = float(np.linalg.norm(rb.std(axis=0)))
        spread_n = float(np.linalg.norm(rn.std(axis=0)))
        return spread_b > cfg.ratio * spread_n
