"""A small self-contained flight simulator for estimator tests (independent of scenario.py).

S-turns with bank and pitch changes, or level flight; constant Earth field; Poisson carrier;
white fluxgate and attitude noise.  Truth is returned alongside the inputs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from magheading.estimation.inputs import FieldPrior, FilterInputs
from magheading.frames import body_field, wrap_angle


@dataclass
class SynthFlight:
    inputs: FilterInputs
    truth_x: np.ndarray  # (N, 15)
    time_s: np.ndarray


def synth_flight(
    rng: np.random.Generator,
    *,
    minutes: float = 10.0,
    rate_hz: float = 10.0,
    manoeuvres: bool = True,
    total_nT: float = 52000.0,
    inclination_deg: float = 65.0,
    induced_sigma: float = 0.03,
    permanent_sigma_nT: float = 2000.0,
    mag_noise_nT: float = 10.0,
    attitude_noise_deg: float = 0.05,
    heading0_deg: float | None = None,
) -> SynthFlight:
    n = int(minutes * 60 * rate_hz) + 1
    t = np.arange(n) / rate_hz
    dt = np.r_[0.0, np.diff(t)]
    if manoeuvres:
        roll = np.radians(30.0) * np.sin(2 * np.pi * t / 60.0)
        pitch = np.radians(5.0) * np.sin(2 * np.pi * t / 23.0)
        rate = 9.81 * np.tan(roll) / 60.0  # coordinated turn at 60 m/s
    else:  # level flight with slow heading changes (flat turns, 360° over 10 min)
        roll = np.zeros(n)
        pitch = np.zeros(n)
        rate = np.full(n, np.radians(0.6))
    h0 = np.radians(rng.uniform(0, 360) if heading0_deg is None else heading0_deg)
    # heading from rate, exact interval-mean convention
    psi = wrap_angle(h0 + np.cumsum(np.r_[0.0, rate[1:] * dt[1:]]))
    rate_in = np.r_[0.0, rate[1:]]
    A = rng.normal(0, induced_sigma, (3, 3))
    p = rng.normal(0, permanent_sigma_nT, 3)
    inc = np.radians(inclination_deg)
    H = body_field(psi, pitch, roll, total_nT, inc)
    r = H @ (np.eye(3) + A).T + p + rng.normal(0, mag_noise_nT, (n, 3))
    att_sig = np.radians(attitude_noise_deg)
    pm = pitch + rng.normal(0, att_sig, n)
    rm = roll + rng.normal(0, att_sig, n)
    # pitch and roll rates of the interval before each sample (the FilterInputs contract: the
    # lag term must not share this sample's attitude error)
    rates = np.column_stack([rate_in, np.r_[0, 0, np.diff(pm)[:-1]] * rate_hz,
                             np.r_[0, 0, np.diff(rm)[:-1]] * rate_hz])
    rates[0] = 0.0
    prior = FieldPrior(np.zeros(n), np.full(n, inc), np.full(n, total_nT), "synthetic")
    inputs = FilterInputs(t, dt, r, pm, rm, rates, np.zeros((n, 3)), prior)
    truth = np.zeros((n, 15))
    truth[:, 0] = psi
    truth[:, 1] = inc
    truth[:, 2] = total_nT
    truth[:, 3:12] = A.ravel()
    truth[:, 12:15] = p
    return SynthFlight(inputs, truth, t)


def delayed_magnetometer(rec, delay_s: float):
    """The same flight record with the magnetometer ``delay_s`` behind the attitude (s)."""
    from magheading.record import FlightRecord

    df = rec.data.copy()
    t = df["time_s"].to_numpy()
    for c in ("mag_x_nT", "mag_y_nT", "mag_z_nT"):
        df[c] = np.interp(t - delay_s, t, df[c].to_numpy())
    return FlightRecord(df, dict(rec.meta))
