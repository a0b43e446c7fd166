"""The benchmark's hand-written filterpy model (benchmarks/fair_filterpy.py) computes the same
h, H and J as the numpy reference of the measurement model, and its H matches finite differences.
"""

from __future__ import annotations

import sys
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

from fair_filterpy import measurement_fair  # noqa: E402

from magheading.estimation.reference import measurement_reference  # noqa: E402

# column blocks of H that share a scale: psi, I, T, the soft-iron entries, the offsets
_BLOCKS = (slice(0, 1), slice(1, 2), slice(2, 3), slice(3, 12), slice(12, 15))


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    """Largest difference relative to the largest entry of ``b``."""
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def _cases(n: int, seed: int):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        x = np.empty(15)
        x[0] = rng.uniform(-np.pi, np.pi)
        x[1] = rng.uniform(-1.4, 1.4)
        x[2] = rng.uniform(20000.0, 65000.0)
        x[3:12] = rng.normal(0.0, 0.1, 9)
        x[12:15] = rng.normal(0.0, 3000.0, 3)
        yield x, rng.uniform(-1.4, 1.4), rng.uniform(-np.pi, np.pi)


def _attitude_jacobian_of_reference(x: np.ndarray, pitch: float, roll: float) -> np.ndarray:
    """d h / d (pitch, roll) of the reference's h by complex step (exact to rounding).  The
    reference's own J is a central difference with step 1e-7, good to only ~1e-9 relative."""
    step = 1e-30
    with warnings.catch_warnings():  # the reference writes its (unused) H columns into a real array
        warnings.simplefilter("ignore", np.exceptions.ComplexWarning)
        hp = measurement_reference(x, pitch + 1j * step, roll)[0]
        hr = measurement_reference(x, pitch, roll + 1j * step)[0]
    return np.column_stack([hp.imag, hr.imag]) / step


def test_fair_model_equals_reference() -> None:
    for x, pitch, roll in _cases(200, seed=7):
        h, H, J = measurement_fair(x, pitch, roll)
        hr, Hr, Jr = measurement_reference(x, pitch, roll)
        assert h.shape == (3,) and H.shape == (3, 15) and J.shape == (3, 2)
        assert _rel(h, hr) < 1e-9
        for blk in _BLOCKS:
            assert _rel(H[:, blk], Hr[:, blk]) < 1e-9
        assert np.array_equal(H[:, 12:15], np.eye(3))
        Jc = _attitude_jacobian_of_reference(x, pitch, roll)
        for j in range(2):
            assert _rel(J[:, j], Jc[:, j]) < 1e-9
            # the reference's finite-difference J itself, at the accuracy it has
            assert _rel(J[:, j], Jr[:, j]) < 1e-8


def test_fair_jacobians_match_finite_differences() -> None:
    for x, pitch, roll in _cases(50, seed=8):
        _, H, J = measurement_fair(x, pitch, roll)
        Hfd = np.empty((3, 15))
        for i in range(15):
            step = 1e-6 * max(1.0, abs(x[i]))
            xp, xm = x.copy(), x.copy()
            xp[i] += step
            xm[i] -= step
            Hfd[:, i] = (measurement_fair(xp, pitch, roll)[0]
                         - measurement_fair(xm, pitch, roll)[0]) / (2 * step)
        for blk in _BLOCKS:
            assert _rel(H[:, blk], Hfd[:, blk]) < 1e-7
        step = 1e-6
        Jfd = np.column_stack([
            (measurement_fair(x, pitch + step, roll)[0]
             - measurement_fair(x, pitch - step, roll)[0]) / (2 * step),
            (measurement_fair(x, pitch, roll + step)[0]
             - measurement_fair(x, pitch, roll - step)[0]) / (2 * step),
        ])
        for j in range(2):
            assert _rel(J[:, j], Jfd[:, j]) < 1e-7
