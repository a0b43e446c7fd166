"""Compare two compass calibrations (``calibrate --export json``): coefficient changes with
their σ, whether they are significant, and their effect on the level-flight heading.

The two calibrations come from different flights, so their errors are taken as independent:
the change ``Δ = x₂ − x₁`` of the 12 coefficients (a … k, P, Q, R) has covariance
``C₁ + C₂``.  Each coefficient is significant when ``|Δ| > z·σ_Δ``; the whole change when its
χ² statistic ``Δᵀ (C₁ + C₂)⁻¹ Δ`` (12 degrees of freedom) has a p-value below ``alpha``.
The heading effect is the error of a level flight of a carrier whose field is now
calibration 2 while the compensation still applies calibration 1, on every heading.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .frames import body_field, tilt_compensated_heading, wrap_angle
from .record import COEFF_NAMES

__all__ = ["CalibrationComparison", "compare_calibrations", "load_calibration"]

NAMES: tuple[str, ...] = (*COEFF_NAMES, "P_nT", "Q_nT", "R_nT")


def load_calibration(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Coefficients (12,) and covariance (12, 12) of a ``calibrate --export json`` file.

    Raises
    ------
    ValueError
        Naming the file and the missing or malformed key.
    """
    path = Path(path)
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: cannot be read as a calibration JSON: {exc}") from exc
    try:
        a = np.asarray(d["A"], float)
        p = np.asarray(d["p_nT"], float)
        cov = np.asarray(d["covariance"], float)
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{path}: not a `calibrate --export json` file (needs A, p_nT, "
                         f"covariance): {exc}") from exc
    if a.shape != (3, 3) or p.shape != (3,) or cov.shape != (12, 12):
        raise ValueError(f"{path}: A must be 3×3, p_nT 3 and covariance 12×12 (got "
                         f"{a.shape}, {p.shape}, {cov.shape})")
    return np.r_[a.ravel(), p], cov


@dataclass(frozen=True)
class CalibrationComparison:
    """Result of :func:`compare_calibrations`; angles in degrees."""

    delta: np.ndarray  # (12,)
    sigma: np.ndarray  # (12,)
    significant: np.ndarray  # (12,) bool
    chi2: float
    p_value: float
    significant_overall: bool
    heading_rms_deg: float
    heading_max_deg: float

    def to_dict(self) -> dict[str, Any]:
        return {
            "coefficients": {n: {"delta": float(d), "sigma": float(s), "z": float(d / s),
                                 "significant": bool(g)}
                             for n, d, s, g in zip(NAMES, self.delta, self.sigma,
                                                   self.significant, strict=True)},
            "chi2": self.chi2, "dof": 12, "p_value": self.p_value,
            "significant": self.significant_overall,
            "heading_effect_rms_deg": self.heading_rms_deg,
            "heading_effect_max_deg": self.heading_max_deg,
        }


def compare_calibrations(x1: np.ndarray, c1: np.ndarray, x2: np.ndarray, c2: np.ndarray, *,
                         total_nT: float = 50000.0, inclination_deg: float = 65.0,
                         z: float = 3.0, alpha: float = 0.01) -> CalibrationComparison:
    """Compare calibration 2 with calibration 1 (see the module docstring).

    Parameters
    ----------
    x1, x2 : ndarray, shape (12,)
        a … k (dimensionless) and P, Q, R (nT).
    c1, c2 : ndarray, shape (12, 12)
        Their covariances.
    total_nT, inclination_deg : float
        Earth field of the level flight used for the heading effect.
    z : float
        Per-coefficient significance threshold in σ.
    alpha : float
        Level of the joint χ² test.
    """
    from scipy.stats import chi2 as chi2_dist

    delta = np.asarray(x2, float) - np.asarray(x1, float)
    cov = np.asarray(c1, float) + np.asarray(c2, float)
    sigma = np.sqrt(np.diag(cov))
    stat = float(delta @ np.linalg.lstsq(cov, delta, rcond=None)[0])
    p_value = float(chi2_dist.sf(stat, 12))
    psi = np.radians(np.arange(0.0, 360.0, 1.0))
    zero = np.zeros_like(psi)
    h = body_field(psi, zero, zero, total_nT, np.radians(inclination_deg))
    a1, p1 = x1[:9].reshape(3, 3), x1[9:]
    a2, p2 = x2[:9].reshape(3, 3), x2[9:]
    r = h @ (np.eye(3) + a2).T + p2  # what the sensor measures now
    comp = np.linalg.solve(np.eye(3) + a1, (r - p1).T).T  # compensated with the old one
    err = np.degrees(wrap_angle(tilt_compensated_heading(comp, zero, zero) - psi))
    return CalibrationComparison(delta, sigma, np.abs(delta) > z * sigma, stat, p_value,
                                 p_value < alpha, float(np.sqrt(np.mean(err**2))),
                                 float(np.max(np.abs(err))))
