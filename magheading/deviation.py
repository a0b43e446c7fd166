"""Classical compass deviation (coefficients A–E) from the Poisson coefficients.

Sign convention
---------------
The deviation is what must be **added to the compass reading to get the magnetic heading**:

``δ = ψ_m − ψ_c``   (positive when the compass reads too low, i.e. "easterly" deviation)

where ``ψ_c`` is the heading a level compass computes from the distorted field and ``ψ_m`` the
magnetic heading.  For level flight, with ``λ = 1 + (a + e)/2``, ``H`` the horizontal and ``Z``
the vertical Earth field (nT),

``A = (d − b)/(2λ)``, ``B = (cZ + P)/(λH)``, ``C = (fZ + Q)/(λH)``, ``D = (a − e)/(2λ)``,
``E = (b + d)/(2λ)``

and, to first order in the coefficients,
``δ(ψ) ≈ A + B sin ψ + C cos ψ + D sin 2ψ + E cos 2ψ``.  With this sign convention the formulas
hold as written (checked numerically against :func:`exact_deviation` in the tests).

The same five coefficients also give the deviation exactly (level compass, any coefficient size):
rotating the distorted horizontal field into the magnetic frame gives

``tan δ = (A + B sin ψ + C cos ψ + D sin 2ψ + E cos 2ψ)
/ (1 + B cos ψ − C sin ψ + D cos 2ψ − E sin 2ψ)``

with ``ψ`` the magnetic heading (:func:`deviation_curve_exact`).  The first-order curve is off by
terms of second order: about 0.1° for horizontal coefficients of 0.03, ``|c|, |f|`` below 0.003 and
a few hundred nT of permanent field at 70° inclination, but already ~1.5° when ``cZ`` reaches
thousands of nT.

All coefficients are angles in rad (the formula's coefficients are small-angle ratios).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from magheading.frames import wrap_angle

__all__ = [
    "DeviationError",
    "DeviationCoefficients",
    "deviation_coefficients",
    "deviation_curve",
    "deviation_curve_exact",
    "exact_deviation",
    "fit_deviation_from_swing",
]


class DeviationError(ValueError):
    """Bad input to a deviation computation (the message names the argument)."""


@dataclass(frozen=True)
class DeviationCoefficients:
    """Classical deviation coefficients, rad (``δ = ψ_m − ψ_c``, see module docstring)."""

    A_rad: float
    B_rad: float
    C_rad: float
    D_rad: float
    E_rad: float

    def as_array(self) -> NDArray[np.float64]:
        """``[A, B, C, D, E]``, shape (5,), rad."""
        return np.array([self.A_rad, self.B_rad, self.C_rad, self.D_rad, self.E_rad])

    def as_degrees(self) -> dict[str, float]:
        """``{"A_deg": …, …, "E_deg": …}`` for reports."""
        values = self.as_array()
        return {f"{k}_deg": float(np.degrees(v)) for k, v in zip("ABCDE", values, strict=True)}


def _check_poisson(A: ArrayLike, p_nT: ArrayLike) -> tuple[NDArray, NDArray]:
    a = np.asarray(A, dtype=float)
    p = np.asarray(p_nT, dtype=float)
    if a.shape != (3, 3):
        raise DeviationError(f"A: expected shape (3, 3), got {a.shape}")
    if p.shape != (3,):
        raise DeviationError(f"p_nT: expected shape (3,), got {p.shape}")
    return a, p


def deviation_coefficients(
    A: ArrayLike, p_nT: ArrayLike, inclination_rad: float, total_nT: float
) -> DeviationCoefficients:
    """Classical deviation coefficients of a level compass.

    Parameters
    ----------
    A : array_like, shape (3, 3)
        Induced Poisson coefficients, dimensionless.
    p_nT : array_like, shape (3,)
        Permanent field ``[P, Q, R]``, nT.
    inclination_rad : float
        Inclination ``I``, rad (positive down).
    total_nT : float
        Total intensity ``T``, nT (> 0).

    Returns
    -------
    DeviationCoefficients
        ``A…E`` in rad.
    """
    a, p = _check_poisson(A, p_nT)
    if not (np.isfinite(total_nT) and total_nT > 0):
        raise DeviationError(f"total_nT: must be > 0, got {total_nT}")
    h = total_nT * np.cos(inclination_rad)
    z = total_nT * np.sin(inclination_rad)
    if h <= 0:
        raise DeviationError(f"inclination_rad: {inclination_rad} leaves no horizontal field")
    lam = 1.0 + 0.5 * (a[0, 0] + a[1, 1])
    return DeviationCoefficients(
        A_rad=float((a[1, 0] - a[0, 1]) / (2 * lam)),
        B_rad=float((a[0, 2] * z + p[0]) / (lam * h)),
        C_rad=float((a[1, 2] * z + p[1]) / (lam * h)),
        D_rad=float((a[0, 0] - a[1, 1]) / (2 * lam)),
        E_rad=float((a[0, 1] + a[1, 0]) / (2 * lam)),
    )


def _basis(psi: NDArray) -> NDArray:
    return np.stack(
        [np.ones_like(psi), np.sin(psi), np.cos(psi), np.sin(2 * psi), np.cos(2 * psi)], axis=-1
    )


def deviation_curve(coeffs: DeviationCoefficients, heading_mag_rad: ArrayLike) -> NDArray:
    """``δ(ψ) = A + B sin ψ + C cos ψ + D sin 2ψ + E cos 2ψ``.

    Parameters
    ----------
    coeffs : DeviationCoefficients
        Coefficients, rad.
    heading_mag_rad : array_like, shape (...)
        Magnetic heading ``ψ_m``, rad.

    Returns
    -------
    ndarray, shape (...)
        Deviation ``ψ_m − ψ_c``, rad.
    """
    psi = np.asarray(heading_mag_rad, dtype=float)
    return _basis(psi) @ coeffs.as_array()


def deviation_curve_exact(coeffs: DeviationCoefficients, heading_mag_rad: ArrayLike) -> NDArray:
    """Exact level-compass deviation from ``A…E`` (see module docstring).

    Parameters
    ----------
    coeffs : DeviationCoefficients
        Coefficients, rad (as ratios, exactly as :func:`deviation_coefficients` returns them).
    heading_mag_rad : array_like, shape (...)
        Magnetic heading ``ψ_m``, rad.

    Returns
    -------
    ndarray, shape (...)
        ``ψ_m − ψ_c``, rad, wrapped to ``(-π, π]``.
    """
    psi = np.asarray(heading_mag_rad, dtype=float)
    _, cb, cc, cd, ce = coeffs.as_array()
    num = _basis(psi) @ coeffs.as_array()
    den = 1.0 + cb * np.cos(psi) - cc * np.sin(psi) + cd * np.cos(2 * psi) - ce * np.sin(2 * psi)
    return wrap_angle(np.arctan2(num, den))


def exact_deviation(
    A: ArrayLike,
    p_nT: ArrayLike,
    inclination_rad: float,
    total_nT: float,
    heading_mag_rad: ArrayLike,
) -> NDArray:
    """Exact level-flight deviation ``ψ_m − ψ_c`` of a compass in the distorted field.

    The Earth field of a level vehicle at magnetic heading ``ψ_m`` is
    ``H = [T cos I cos ψ_m, −T cos I sin ψ_m, T sin I]``; the compass sees
    ``r = (I + A) H + p`` and reads ``ψ_c = atan2(−r_y, r_x)``.

    Parameters
    ----------
    A, p_nT, inclination_rad, total_nT
        As in :func:`deviation_coefficients`.
    heading_mag_rad : array_like, shape (...)
        Magnetic headings, rad.

    Returns
    -------
    ndarray, shape (...)
        ``wrap(ψ_m − ψ_c)``, rad.
    """
    a, p = _check_poisson(A, p_nT)
    psi = np.asarray(heading_mag_rad, dtype=float)
    h = total_nT * np.cos(inclination_rad)
    z = total_nT * np.sin(inclination_rad)
    field = np.stack([h * np.cos(psi), -h * np.sin(psi), np.full_like(psi, z)], axis=-1)
    r = field + field @ a.T + p
    psi_c = np.arctan2(-r[..., 1], r[..., 0])
    return wrap_angle(psi - psi_c)


def fit_deviation_from_swing(
    heading_mag_rad: ArrayLike, compass_heading_rad: ArrayLike
) -> DeviationCoefficients:
    """Least-squares deviation coefficients from a compass swing.

    Parameters
    ----------
    heading_mag_rad : array_like, shape (N,)
        Reference magnetic headings of the swing, rad (8 or more well-spread headings are the
        usual practice; at least 5 with distinct values are needed).
    compass_heading_rad : array_like, shape (N,)
        Compass readings at those headings, rad.

    Returns
    -------
    DeviationCoefficients
        Fit of ``wrap(ψ_m − ψ_c) = A + B sin ψ_m + C cos ψ_m + D sin 2ψ_m + E cos 2ψ_m``.
    """
    psi = np.asarray(heading_mag_rad, dtype=float).ravel()
    comp = np.asarray(compass_heading_rad, dtype=float).ravel()
    if psi.size != comp.size:
        raise DeviationError(
            f"compass_heading_rad has {comp.size} values but heading_mag_rad has {psi.size}"
        )
    if psi.size < 5:
        raise DeviationError(f"heading_mag_rad: {psi.size} headings; at least 5 are needed")
    if not (np.all(np.isfinite(psi)) and np.all(np.isfinite(comp))):
        raise DeviationError("heading_mag_rad / compass_heading_rad: contain NaN or inf")
    g = _basis(psi)
    if np.linalg.matrix_rank(g) < 5:
        raise DeviationError(
            "heading_mag_rad: headings are not spread enough to separate A…E (rank < 5)"
        )
    delta = wrap_angle(psi - comp)
    sol, *_ = np.linalg.lstsq(g, delta, rcond=None)
    return DeviationCoefficients(*(float(v) for v in sol))
