"""Plain-numpy reference of the core measurement model (no lag, no optional states).

Written with matrices, the way the equations read, independently of the compiled scalar code in
:mod:`.models`; the tests compare the two, and the benchmark drives filterpy with it.
"""

from __future__ import annotations

import numpy as np

__all__ = ["measurement_reference"]


def _rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]])


def _ry(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


def measurement_reference(
    x: np.ndarray, pitch_rad: float, roll_rad: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(h (3,), H (3, 15), J_att (3, 2))`` of ``h = (I + A) R_x R_y R_z u + p``."""
    psi, inc, tot = x[0], x[1], x[2]
    soft = np.eye(3) + x[3:12].reshape(3, 3)
    rxy = _rx(roll_rad) @ _ry(pitch_rad)
    c = rxy @ _rz(psi)
    u = tot * np.array([np.cos(inc), 0.0, np.sin(inc)])
    w = c @ u
    h = soft @ w + x[12:15]
    H = np.zeros((3, 15))
    d_rz = np.array([[-np.sin(psi), np.cos(psi), 0.0], [-np.cos(psi), -np.sin(psi), 0.0],
                     [0.0, 0.0, 0.0]])
    H[:, 0] = soft @ (rxy @ d_rz @ u)
    H[:, 1] = soft @ (c @ (tot * np.array([-np.sin(inc), 0.0, np.cos(inc)])))
    H[:, 2] = soft @ (c @ (u / tot))
    H[:, 3:12] = np.kron(np.eye(3), w)
    H[:, 12:15] = np.eye(3)
    eps = 1e-7
    J = np.zeros((3, 2))
    J[:, 0] = soft @ ((_rx(roll_rad) @ (_ry(pitch_rad + eps) - _ry(pitch_rad - eps)) / (2 * eps))
                      @ _rz(psi) @ u)
    J[:, 1] = soft @ (((_rx(roll_rad + eps) - _rx(roll_rad - eps)) / (2 * eps)) @ _ry(pitch_rad)
                      @ _rz(psi) @ u)
    return h, H, J
