"""EKF speed: one predict+update of the 15-state filter vs filterpy's ExtendedKalmanFilter on the
same model in the same process, and a batch of independent filters (Monte Carlo).

filterpy runs the best plain-numpy model of the same equations (benchmarks/fair_filterpy.py:
analytic Jacobian, rotations built once per step); filterpy_core_us is filterpy's predict() +
update() alone, with the model's outputs computed before timing.

The last line printed is JSON: ekf_step_us, filterpy_step_us, filterpy_core_us, speedup
(filterpy_step_us / ekf_step_us), batch_filter_steps_per_s.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from fair_filterpy import measurement_fair  # noqa: E402
from synth import synth_flight  # noqa: E402

from magheading.estimation.ekf import FilterConfig, FilterKind, initial_state  # noqa: E402
from magheading.estimation.engine import Engine  # noqa: E402
from magheading.estimation.stepper import run_batch  # noqa: E402


def main() -> None:
    f = synth_flight(np.random.default_rng(1), minutes=10)
    inp = f.inputs
    cfg = FilterConfig(kind=FilterKind.EKF, gate_probability=1.0)
    x0, P0 = initial_state(inp, cfg)
    n, N = x0.size, len(inp)
    engine = Engine(cfg)
    state0 = engine.state_from_prior(x0, P0)

    def ours() -> float:
        # the engine's batch path (its one compiled policy loop over the whole log)
        t = time.perf_counter()
        engine.run(state0, inp)
        return (time.perf_counter() - t) / N

    ours()  # compile
    ekf_us = min(ours() for _ in range(5)) * 1e6

    from filterpy.kalman import ExtendedKalmanFilter

    # filterpy drives the model as a competent filterpy user writes it: plain numpy with an
    # analytic Jacobian and each rotation evaluated once (benchmarks/fair_filterpy.py, tested equal
    # to the reference implementation), one evaluation per step shared by Hx, HJacobian and R.
    # Constants are read once before the loop (cfg.q_rate and cfg.att_var are properties that
    # build a new array on every access, ~10 µs a step if read inside it).
    q_rate, att_var, R_mag = cfg.q_rate, cfg.att_var, cfg.mag_noise_nT**2 * np.eye(3)
    dts, rates, pitch_k, roll_k, mag = (inp.dt_s, inp.rates_rad_s[:, 0], inp.pitch_rad,
                                        inp.roll_rad, inp.mag_nT)
    ekf = ExtendedKalmanFilter(dim_x=n, dim_z=3)

    def run_filterpy(steps: int) -> float:
        ekf.x, ekf.P = x0.copy(), P0.copy()
        t = time.perf_counter()
        for k in range(1, steps + 1):
            dt = dts[k]
            ekf.x[0] += rates[k] * dt
            ekf.Q = np.diag(q_rate * dt)
            ekf.predict()
            h, H, J = measurement_fair(ekf.x, pitch_k[k], roll_k[k])
            R = R_mag + (J * att_var) @ J.T
            ekf.update(mag[k], lambda x, H=H: H, lambda x, h=h: h, R=R)
        return (time.perf_counter() - t) / steps

    run_filterpy(50)
    fp_us = min(run_filterpy(2000) for _ in range(3)) * 1e6

    # filterpy's own linear algebra: predict() + update() with Q, R, h and H of every step computed
    # before the clock starts (recorded from a run of the fair model, so the numbers are realistic)
    core_steps = 2000
    rec_Q, rec_R, rec_h, rec_H = [], [], [], []
    ekf.x, ekf.P = x0.copy(), P0.copy()
    for k in range(1, core_steps + 1):
        dt = dts[k]
        ekf.x[0] += rates[k] * dt
        ekf.Q = np.diag(q_rate * dt)
        ekf.predict()
        h, H, J = measurement_fair(ekf.x, pitch_k[k], roll_k[k])
        R = R_mag + (J * att_var) @ J.T
        ekf.update(mag[k], lambda x, H=H: H, lambda x, h=h: h, R=R)
        rec_Q.append(ekf.Q)
        rec_R.append(R)
        rec_h.append(lambda x, h=h: h)
        rec_H.append(lambda x, H=H: H)
    z = list(mag[1:core_steps + 1])

    def run_filterpy_core() -> float:
        ekf.x, ekf.P = x0.copy(), P0.copy()
        t = time.perf_counter()
        for k in range(core_steps):
            ekf.Q = rec_Q[k]
            ekf.predict()
            ekf.update(z[k], rec_H[k], rec_h[k], R=rec_R[k])
        return (time.perf_counter() - t) / core_steps

    fp_core_us = min(run_filterpy_core() for _ in range(3)) * 1e6

    B, M = 2000, 1000
    X = np.repeat(x0[None], B, axis=0)
    Ps = np.repeat(P0[None], B, axis=0)
    Z = np.repeat(inp.mag_nT[None, :M], B, axis=0)
    pitch = np.repeat(inp.pitch_rad[None, :M], B, axis=0)
    roll = np.repeat(inp.roll_rad[None, :M], B, axis=0)
    rates = np.repeat(inp.rates_rad_s[None, :M], B, axis=0)
    dt = np.repeat(inp.dt_s[None, :M], B, axis=0)
    oh, os_ = np.empty((B, M)), np.empty((B, M))
    run_batch(X[:2].copy(), Ps[:2].copy(), Z[:2], pitch[:2], roll[:2], rates[:2], dt[:2],
              cfg.q_rate, cfg.mag_noise_nT**2, cfg.att_var, np.inf, cfg.max_consecutive_gated,
              oh[:2], os_[:2])
    best = np.inf
    for _ in range(3):
        Xc, Pc = X.copy(), Ps.copy()
        t = time.perf_counter()
        run_batch(Xc, Pc, Z, pitch, roll, rates, dt, cfg.q_rate, cfg.mag_noise_nT**2,
                  cfg.att_var, np.inf, cfg.max_consecutive_gated, oh, os_)
        best = min(best, time.perf_counter() - t)
    batch_rate = B * M / best
    print(f"compiled EKF step (predict + Joseph update, 15 states, 3 measurements): {ekf_us:.2f} µs")
    print(f"filterpy ExtendedKalmanFilter, same model in numpy (analytic):    {fp_us:.1f} µs")
    print(f"  of which filterpy's predict() + update() alone:                 {fp_core_us:.1f} µs")
    print(f"batch of {B} independent filters × {M} steps: {batch_rate:.3g} filter-steps/s")
    print(json.dumps({"ekf_step_us": round(ekf_us, 3), "filterpy_step_us": round(fp_us, 2),
                      "filterpy_core_us": round(fp_core_us, 2),
                      "speedup": round(fp_us / ekf_us, 1),
                      "batch_filter_steps_per_s": round(batch_rate)}))


if __name__ == "__main__":
    main()
