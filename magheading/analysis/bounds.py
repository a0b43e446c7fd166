"""Posterior Cramér–Rao bound and observability of the heading problem along a trajectory.

PCRB: for the model of :mod:`magheading.estimation.models` (``Φ`` = identity plus known inputs,
additive random walks, additive Gaussian measurement noise) the Tichavský recursion of the
Bayesian information ``J`` reduces to the Kalman covariance recursion with the Jacobian taken at
the *true* state and the *true* attitude::

    P⁻ = P + Q Δt,    P = (P⁻⁻¹ + Hᵀ R⁻¹ H)⁻¹

(evaluated in the equivalent Joseph form).  Known change events add their jump covariance at the
change time (the "known change time" bound of SPEC §4).

Observability: the information matrix ``Λ = Σ Hᵀ R⁻¹ H`` over a flight, normalized by the prior
standard deviations; its small eigenvalues are the directions the flight does not make
observable.  They are named by matching against the known degeneracies of SPEC §3.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..estimation.ekf import FilterConfig, initial_state
from ..estimation.inputs import FilterInputs
from ..estimation.layout import CORE_LABELS, N_CORE
from ..estimation.models import measurement_model
from ..record import COEFF_NAMES, FlightRecord

__all__ = ["truth_states", "pcrb", "information_matrix", "Observability", "observability"]


def truth_states(record: FlightRecord) -> np.ndarray:
    """True 15-state path ``[ψ_m, I, T, a…k, P, Q, R]`` (N, 15) from a simulated record."""
    if not record.has_truth:
        raise ValueError("the record has no truth columns (a simulated record is needed)")
    d = record.data
    x = np.zeros((len(d), N_CORE))
    x[:, 0] = np.radians(d["true_heading_mag_deg"].to_numpy(float))
    x[:, 1] = np.radians(d["true_inclination_deg"].to_numpy(float))
    x[:, 2] = d["true_field_nT"].to_numpy(float)
    x[:, 3:12] = d[[f"true_{c}" for c in COEFF_NAMES]].to_numpy(float)
    x[:, 12:15] = d[["true_P_nT", "true_Q_nT", "true_R_nT"]].to_numpy(float)
    return x


def _true_attitude(record: FlightRecord, inputs: FilterInputs) -> tuple[np.ndarray, np.ndarray]:
    d = record.data
    if "true_pitch_deg" in d and "true_roll_deg" in d:
        return (np.radians(d["true_pitch_deg"].to_numpy(float)),
                np.radians(d["true_roll_deg"].to_numpy(float)))
    return inputs.pitch_rad, inputs.roll_rad


def _jacobian(x: np.ndarray, pitch: float, roll: float, rates: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
    n = x.size
    h = np.zeros(3)
    H = np.zeros((3, n))
    J = np.zeros((3, 2))
    measurement_model(x, pitch, roll, rates[0], rates[1], rates[2], -1, -1, h, H, J)
    return H, J


def pcrb(
    record: FlightRecord,
    inputs: FilterInputs,
    config: FilterConfig | None = None,
    jump_covariance: np.ndarray | None = None,
) -> np.ndarray:
    """PCRB standard deviations of the 15 core states along the record's truth.

    Parameters
    ----------
    record : FlightRecord
        Simulated record with truth columns (``true_event`` marks known change times).
    inputs : FilterInputs
        The same record prepared for the filter (time steps, rates).
    config : FilterConfig, optional
        Priors, random walks and noise levels (the filter's own, for a like-for-like ratio).
    jump_covariance : ndarray (15, 15), optional
        Covariance added at each known change (when ``true_event`` increments).

    Returns
    -------
    ndarray (N, 15)
        Bound on the standard deviation of each state after each sample (rad, nT, 1).
    """
    cfg = config or FilterConfig()
    cfg = FilterConfig(**{**cfg.__dict__, "yaw_rate_bias": False, "lag": False})
    xt = truth_states(record)
    _, P0 = initial_state(inputs, cfg)
    P = P0.copy()
    q = cfg.q_rate
    pitch, roll = _true_attitude(record, inputs)
    att_var = cfg.att_var
    mag_var = cfg.mag_noise_nT**2
    events = (record.column("true_event") if "true_event" in record.data
              else np.zeros(len(record)))
    out = np.empty((len(record), N_CORE))
    for k in range(len(record)):
        P[np.diag_indices(N_CORE)] += q * inputs.dt_s[k]
        if k > 0 and jump_covariance is not None and events[k] != events[k - 1]:
            P += jump_covariance
        H, J = _jacobian(xt[k], pitch[k], roll[k], inputs.rates_rad_s[k])
        R = mag_var * np.eye(3) + (J * att_var) @ J.T
        S = H @ P @ H.T + R
        K = np.linalg.solve(S, H @ P).T
        M = np.eye(N_CORE) - K @ H
        P = M @ P @ M.T + K @ R @ K.T
        P = 0.5 * (P + P.T)
        out[k] = np.sqrt(np.maximum(np.diag(P), 0.0))
    return out


def information_matrix(
    states: np.ndarray,
    pitch_rad: np.ndarray,
    roll_rad: np.ndarray,
    rates_rad_s: np.ndarray,
    config: FilterConfig | None = None,
) -> np.ndarray:
    """Data information ``Σ Hᵀ R⁻¹ H`` (15, 15) along a state path (N, 15)."""
    cfg = config or FilterConfig()
    lam = np.zeros((N_CORE, N_CORE))
    att_var = cfg.att_var
    for k in range(states.shape[0]):
        if not np.all(np.isfinite(states[k])):
            continue
        H, J = _jacobian(states[k], pitch_rad[k], roll_rad[k], rates_rad_s[k])
        R = cfg.mag_noise_nT**2 * np.eye(3) + (J * att_var) @ J.T
        lam += H.T @ np.linalg.solve(R, H)
    return lam


_GROUPS: tuple[tuple[str, frozenset[str], frozenset[str]], ...] = (
    ("heading offset ≡ rotation of (I+A) about the vertical (deviation coefficient A)",
     frozenset({"heading_mag"}), frozenset({"b", "d"})),
    ("field modulus T ≡ common scale of (I+A)", frozenset({"field"}),
     frozenset({"a", "e", "k"})),
    ("c·Z + P inseparable (vertical induced vs permanent, x axis)", frozenset({"c"}),
     frozenset({"P"})),
    ("f·Z + Q inseparable (vertical induced vs permanent, y axis)", frozenset({"f"}),
     frozenset({"Q"})),
    ("(1+k)·Z + R inseparable (vertical induced vs permanent, z axis)", frozenset({"k"}),
     frozenset({"R"})),
    ("inclination vs induced coefficients (vertical/horizontal mix)", frozenset({"inclination"}),
     frozenset({"c", "f", "g", "h"})),
)


@dataclass(frozen=True)
class Observability:
    """Spectrum of the prior-normalized information matrix and its weak directions.

    Attributes
    ----------
    eigenvalues : ndarray (15,)
        Ascending; 1 means the flight adds as much information as the prior in that direction.
    eigenvectors : ndarray (15, 15)
        Columns, in prior-σ units.
    weak : list of (eigenvalue, description, components)
        Directions with eigenvalue below ``threshold``; components are (label, weight) pairs.
    posterior_sigma : ndarray (15,)
        σ of each state from prior + flight information (no process noise).
    """

    eigenvalues: np.ndarray
    eigenvectors: np.ndarray
    weak: list[tuple[float, str, list[tuple[str, float]]]]
    posterior_sigma: np.ndarray
    threshold: float

    def lines(self) -> list[str]:
        out = ["information-matrix spectrum (prior-normalized; <1: the flight adds less than "
               "the prior):"]
        out.append("  " + " ".join(f"{v:.3g}" for v in self.eigenvalues))
        if not self.weak:
            out.append(f"no direction below {self.threshold:g}: all combinations observable")
        for val, desc, comps in self.weak:
            terms = " ".join(f"{w:+.2f}·{lbl}" for lbl, w in comps)
            out.append(f"weak ({val:.3g}): {desc}: {terms}")
        sig = self.posterior_sigma
        out.append(f"posterior σ: heading {np.degrees(sig[0]):.3g}°, inclination "
                   f"{np.degrees(sig[1]):.3g}°, field {sig[2]:.3g} nT")
        return out


def _describe(vec: np.ndarray) -> tuple[str, list[tuple[str, float]]]:
    w = vec / np.max(np.abs(vec))
    order = np.argsort(-np.abs(w))
    comps = [(CORE_LABELS[i], float(w[i])) for i in order if abs(w[i]) >= 0.02][:6]
    present = {lbl for lbl, _ in comps}
    for desc, must, any_of in _GROUPS:
        if must <= present and present & any_of:
            return desc, comps
    return "combination of " + ", ".join(lbl for lbl, _ in comps), comps


def observability(
    states: np.ndarray,
    pitch_rad: np.ndarray,
    roll_rad: np.ndarray,
    rates_rad_s: np.ndarray,
    prior_sigma: np.ndarray,
    config: FilterConfig | None = None,
    threshold: float = 1.0,
) -> Observability:
    """Observability of the 15 core states for a flight.

    Parameters
    ----------
    states : ndarray (N, 15)
        Linearization path (the estimate, or the truth of a simulation).
    pitch_rad, roll_rad : ndarray (N,)
    rates_rad_s : ndarray (N, 3)
    prior_sigma : ndarray (15,)
        Prior σ used to normalize (states with σ = 0 are excluded).
    threshold : float
        Eigenvalues below it are reported as weak directions.
    """
    lam = information_matrix(states, pitch_rad, roll_rad, rates_rad_s, config)
    s = np.where(prior_sigma > 0, prior_sigma, 0.0)
    lam_n = lam * np.outer(s, s)
    vals, vecs = np.linalg.eigh(0.5 * (lam_n + lam_n.T))
    weak = []
    for i in range(vals.size):
        if vals[i] < threshold and np.any(s > 0):
            desc, comps = _describe(vecs[:, i])
            weak.append((float(vals[i]), desc, comps))
    free = s > 0
    post = np.zeros(N_CORE)
    info = lam[np.ix_(free, free)] + np.diag(1.0 / s[free] ** 2)
    post[free] = np.sqrt(np.diag(np.linalg.inv(info)))
    return Observability(vals, vecs, weak, post, threshold)
