"""The causal update-rate limit (FilterConfig.max_update_rate_hz, estimation/ratelimit.py).

High-rate logs run the engine on block means; every input row still gets an output that uses
no sample after it, batch and live give the same rows, and the limit off (or a log at or below
the limit) is the plain engine run.
"""

from __future__ import annotations

import functools
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from synth import synth_flight

from magheading.estimation.api import EstimateOptions, estimate, estimate_inputs
from magheading.estimation.config import FilterConfig
from magheading.estimation.ekf import run_filter
from magheading.estimation.inputs import slice_inputs
from magheading.estimation.ratelimit import block_factor, block_mean
from magheading.live.loop import LiveEstimator, LoopSettings, state_path_for
from magheading.live.source import InputRow
from magheading.record import FlightRecord, read_frame, read_record

ROOT = Path(__file__).resolve().parents[1]
OFF = FilterConfig(max_update_rate_hz=None)


def _wrap180(a: np.ndarray) -> np.ndarray:
    return (np.asarray(a, float) + 180.0) % 360.0 - 180.0


@functools.lru_cache(maxsize=2)
def _synth(rate_hz: float, minutes: float, seed: int = 4):
    return synth_flight(np.random.default_rng(seed), minutes=minutes, rate_hz=rate_hz)


def test_block_factor_and_the_one_block_mean():
    assert block_factor(1 / 285.7, 30.0) == 10  # BROAD: 28.6 Hz
    assert block_factor(0.1, 30.0) == 1 and block_factor(1 / 30.0, 30.0) == 1
    assert block_factor(0.01, None) == 1 and block_factor(0.01, 0.0) == 1
    assert block_factor(0.0, 30.0) == 1
    x = np.arange(11.0)
    assert np.array_equal(block_mean(x, 3), [1.0, 4.0, 7.0])
    assert np.isnan(block_mean(np.r_[1.0, np.nan, 2.0, 3.0], 2)[0])
    from magheading.io import broad

    assert np.array_equal(broad._block_mean(x, 3), block_mean(x, 3))
    with pytest.raises(ValueError):
        FilterConfig(max_update_rate_hz=-1.0)


def test_limit_off_or_low_rate_is_the_plain_engine_run():
    fl = _synth(10.0, 4.0)
    plain = run_filter(fl.inputs, FilterConfig())
    out = estimate_inputs(None, fl.inputs, EstimateOptions())  # 10 Hz: under the limit
    assert np.array_equal(out.result.x, plain.x) and np.array_equal(out.result.sigma, plain.sigma)
    assert "update_rate_hz" not in out.summary
    hi = _synth(100.0, 1.0)
    off = estimate_inputs(None, hi.inputs, EstimateOptions(config=OFF))
    ref = run_filter(hi.inputs, OFF)
    assert np.array_equal(off.result.x, ref.x) and np.array_equal(off.result.sigma, ref.sigma)
    on = estimate_inputs(None, hi.inputs, EstimateOptions())
    assert not np.array_equal(on.result.x, ref.x)  # the limit does something at 100 Hz


def test_high_rate_rows_are_causal_and_one_per_input_row():
    fl = _synth(100.0, 3.0)
    inp = fl.inputs
    base = estimate_inputs(None, inp, EstimateOptions())
    assert base.summary["update_block_samples"] == 4
    assert math.isclose(base.summary["update_rate_hz"], 25.0)
    assert list(base.frame.columns) == list(estimate_inputs(
        None, inp, EstimateOptions(config=OFF)).frame.columns)
    assert len(base.frame) == len(inp)
    h0 = base.frame["heading_mag_deg"].to_numpy()
    s0 = base.frame["heading_mag_sigma_deg"].to_numpy()
    # a row inside a block (neither its first nor its last): a later change leaves every
    # earlier row alone, and does reach the row itself and later ones
    for k in (4 * 1500 + 2, 4 * 3000 + 1, 4 * 4000 + 3):
        mag = inp.mag_nT.copy()
        mag[k] += 800.0
        pit = inp.pitch_rad.copy()
        pit[k] += 0.02
        changed = replace(inp, mag_nT=mag, pitch_rad=pit)
        fr = estimate_inputs(None, changed, EstimateOptions()).frame
        h = fr["heading_mag_deg"].to_numpy()
        assert np.array_equal(h[:k], h0[:k])
        assert np.array_equal(fr["heading_mag_sigma_deg"].to_numpy()[:k], s0[:k])
        assert not np.array_equal(h[k:], h0[k:])
    # outputs of a prefix are the first rows of the whole log (nothing looks ahead)
    cut = 4 * 2500 + 2
    pre = estimate_inputs(None, slice_inputs(inp, slice(0, cut)), EstimateOptions()).frame
    assert np.array_equal(pre["heading_mag_deg"].to_numpy(), h0[:cut])


def test_high_rate_limit_keeps_accuracy_and_sigma_honest():
    fl = _synth(100.0, 3.0)
    late = fl.time_s > 130.0
    tru = np.degrees(fl.truth_x[:, 0])
    res = {}
    for name, cfg in (("on", FilterConfig()), ("off", OFF)):
        fr = estimate_inputs(None, fl.inputs, EstimateOptions(config=cfg)).frame
        e = _wrap180(fr["heading_mag_deg"].to_numpy() - tru)[late]
        s = fr["heading_mag_sigma_deg"].to_numpy()[late]
        res[name] = (float(np.sqrt(np.mean(e**2))), float(np.mean(np.abs(e) <= 2 * s)))
    rms_on, inside_on = res["on"]
    rms_off, _ = res["off"]
    assert inside_on >= 0.85, res
    assert rms_on <= 1.5 * rms_off + 0.02, res


def test_scattered_missing_rows_do_not_lose_their_blocks():
    fl = _synth(100.0, 3.0)
    inp = fl.inputs
    mag = inp.mag_nT.copy()
    rng = np.random.default_rng(2)
    holes = rng.choice(np.arange(8, len(inp)), size=len(inp) // 25, replace=False)
    mag[holes] = np.nan  # 4 % of rows, scattered: most blocks of 4 keep 3 usable rows
    fr = estimate_inputs(None, replace(inp, mag_nT=mag), EstimateOptions()).frame
    nis = fr["nis"].to_numpy(float)
    ends = np.arange(3, len(inp) - 1, 4)
    assert np.isfinite(nis[ends]).mean() > 0.99  # a block is lost only when all its rows are
    late = fl.time_s > 130.0
    e = _wrap180(fr["heading_mag_deg"].to_numpy() - np.degrees(fl.truth_x[:, 0]))[late]
    s = fr["heading_mag_sigma_deg"].to_numpy()[late]
    assert np.mean(np.abs(e) <= 2 * s) >= 0.85


def test_checkpointed_run_equals_estimate_at_high_rate(tmp_path):
    from magheading.checkpoint import estimate_checkpointed

    rec = _high_rate_record()
    ref = estimate(rec, EstimateOptions())
    out = estimate_checkpointed(rec, EstimateOptions(), tmp_path / "ck", every_s=7.3)
    assert out.summary["update_block_samples"] == 4
    pd.testing.assert_frame_equal(out.frame, ref.frame, check_exact=False, rtol=1e-9,
                                  atol=1e-9)


# ----------------------------------------------------------------------------- live == batch
@functools.lru_cache(maxsize=1)
def _high_rate_record(rate_hz: float = 100.0, minutes: float = 1.5) -> FlightRecord:
    """The seed-paper flight resampled to ``rate_hz`` (the benchmark's way: linear
    interpolation, heading rate from the interpolated integrated rate, white noise added)."""
    from magheading.scenario import simulate

    rec = simulate("seed-paper", seed=3, minutes=minutes)
    df = rec.data
    t = df["time_s"].to_numpy(float)
    tn = np.arange(t[0], t[-1], 1.0 / rate_hz)
    out: dict[str, object] = {"time_s": tn}
    for c in ("mag_x_nT", "mag_y_nT", "mag_z_nT", "pitch_deg", "roll_deg", "ins_yaw_deg"):
        v = df[c].to_numpy(float)
        out[c] = np.interp(tn, t, np.degrees(np.unwrap(np.radians(v))) if c == "ins_yaw_deg"
                           else v)
    cum = np.cumsum(np.r_[0.0, df["yaw_rate_dps"].to_numpy(float)[1:] * np.diff(t)])
    out["yaw_rate_dps"] = np.r_[0.0, np.diff(np.interp(tn, t, cum)) * rate_hz]
    out["ins_yaw_deg"] = np.mod(out["ins_yaw_deg"], 360.0)
    rng = np.random.default_rng(1)
    for c in ("mag_x_nT", "mag_y_nT", "mag_z_nT"):
        out[c] = out[c] + 20.0 * rng.standard_normal(tn.size)
    for c in ("lat_deg", "lon_deg", "alt_m"):  # one position: one field-model call
        out[c] = np.full(tn.size, float(df[c].iloc[0]))
    out["time_utc"] = [str(df["time_utc"].iloc[0])] * tn.size
    return FlightRecord(pd.DataFrame(out), dict(rec.meta))


def _rows(record: FlightRecord) -> list[InputRow]:
    d = record.data
    cols = ["mag_x_nT", "mag_y_nT", "mag_z_nT", "pitch_deg", "roll_deg", "yaw_rate_dps",
            "ins_yaw_deg", "lat_deg", "lon_deg", "alt_m"]
    arr = d[cols].to_numpy(float)
    t = d["time_s"].to_numpy(float) + 5.0
    return [InputRow(float(t[i]), *map(float, arr[i]), str(d["time_utc"].iloc[i]))
            for i in range(len(d))]


def _run_live(log: Path, rows: list[InputRow], checkpoint_s: float) -> int | None:
    """Run every row through a live estimator logging to ``log``; its block size."""
    with LiveEstimator(log, settings=LoopSettings(checkpoint_s=checkpoint_s)) as le:
        for r in rows:
            le.process(r)
        return None if le.stream is None else le.stream.block_rows


def test_live_matches_batch_row_by_row_on_a_high_rate_log(tmp_path):
    rows = _rows(_high_rate_record())
    log = tmp_path / "live.csv"
    assert _run_live(log, rows, 7.0) == 4
    live, _ = read_frame(log)
    out = estimate(read_record(log), EstimateOptions())  # the batch run of the logged inputs
    batch = out.frame
    assert out.summary["update_block_samples"] == 4
    assert len(live) == len(batch) == len(rows)
    assert np.abs(_wrap180(live["heading_mag_deg"] - batch["heading_mag_deg"])).max() < 1e-9
    assert np.allclose(live["heading_mag_sigma_deg"], batch["heading_mag_sigma_deg"],
                       rtol=1e-9, atol=1e-12)
    assert np.allclose(live["P_nT"], batch["P_nT"], rtol=1e-9, atol=1e-6)
    ln, bn = live["nis"].to_numpy(float), batch["nis"].to_numpy(float)
    assert np.array_equal(np.isfinite(ln), np.isfinite(bn))
    assert np.isfinite(bn).sum() < 0.3 * len(bn)  # one update per block of 4 rows
    assert np.allclose(ln[np.isfinite(ln)], bn[np.isfinite(bn)], rtol=1e-7, atol=1e-9)
    assert np.array_equal(live["gated"].to_numpy(bool), batch["gated"].to_numpy(bool))
    assert np.array_equal(live["warmup"].to_numpy(bool), batch["warmup"].to_numpy(bool))


def test_live_resume_inside_a_block_is_exact(tmp_path):
    rows = _rows(_high_rate_record())
    straight = tmp_path / "straight.csv"
    _run_live(straight, rows, 7.3)
    log = tmp_path / "crash.csv"
    le = LiveEstimator(log, settings=LoopSettings(checkpoint_s=7.3))
    stop = 4 * 1600 + 3  # the crash falls inside a block
    for r in rows[:stop]:
        le.process(r)
    le._fh.flush()  # crash: no final checkpoint (the last one was inside a block too)
    del le
    assert state_path_for(log).exists()
    with LiveEstimator(log, settings=LoopSettings(checkpoint_s=7.3)) as le2:
        assert le2.rows == stop
        for r in rows[stop:]:
            le2.process(r)
    a, _ = read_frame(straight)
    b, _ = read_frame(log)
    assert len(a) == len(b) == len(rows)
    assert np.array_equal(a["heading_mag_deg"].to_numpy(), b["heading_mag_deg"].to_numpy())
    assert np.array_equal(a["heading_mag_sigma_deg"].to_numpy(),
                          b["heading_mag_sigma_deg"].to_numpy())


# ----------------------------------------------------------------------------- BROAD
_TRIALS = ("01", "03", "05", "07", "10", "15")


@functools.lru_cache(maxsize=8)
def _broad_score(data: Path, trial: str):
    from magheading.analysis.realdata import run_trial

    hits = sorted(p for p in (data / "broad").glob(f"{trial}_*")
                  if p.suffix in (".mat", ".hdf5"))
    if not hits:
        pytest.skip(f"BROAD trial {trial} not in ../shared/data")
    return run_trial(hits[0])


@pytest.mark.shared_data
@pytest.mark.parametrize("trial", _TRIALS)
def test_broad_full_rate_runs_limited_fast_and_mostly_honest(shared_data, trial):
    """The full 285.7 Hz with defaults: updates at 28.6 Hz, a 3-minute trial within 20 s,
    gated share ≤ 20 % and mostly honest (the first version of the limit lost a quarter of the
    blocks to the cleaner's scattered NaN rows: 33–87 % inside, 26–40 % gated).  Honest is
    judged with the offset fitted after the start window: at least three quarters inside 2σ
    (measured 2026-12-21 with the dense refits: 87/96/97/81/89/97 %; with the own-interval lag
    term and the 5-s correlation time after them 90/95/97/86/89/100 %).  With one offset for
    the whole trial at least 40 % (48/61/89/78/83/96 %, then 65/59/90/90/79/99 %; trial 01, at
    rest for 30 s, has window rows 3–4° off its settled ones; before the dense refits
    88/56/78/85/98/68 %)."""
    sc = _broad_score(shared_data, trial)
    assert sc.rate_hz > 200.0
    assert sc.update_rate_hz is not None and 25.0 < sc.update_rate_hz <= 30.0
    assert sc.wall_s <= 20.0 * max(sc.duration_s, 180.0) / 180.0
    assert sc.gated_share <= 0.20, sc
    assert sc.inside_2sigma_settled_offset >= 0.75, sc
    assert sc.inside_2sigma >= 0.40, sc


@pytest.mark.shared_data
def test_broad_full_rate_acceptance_inside_two_sigma(shared_data):
    """Issue 11 acceptance: ≥ 85 % of the errors inside 2σ on every undisturbed trial, with one
    offset per trial.  Measured 2026-12-25: 94, 98, 97, 98, 88, 100 % since the heading σ takes
    the local field's (``health.local_field_sigma_deg``: the rest spots of 01–07 sit in a field
    250–940 nT weaker than the room's); 91, 97, 91, 83, 82, 99 % without it (an xfail until
    then)."""
    shares = {t: _broad_score(shared_data, t).inside_2sigma for t in _TRIALS}
    assert min(shares.values()) >= 0.85, shares


def test_blocks_start_from_the_first_block_mean_like_a_block_averaged_log():
    """The state the blocks run on is the filter run on the block means from their own first
    sample (ratelimit.heading_from_first_block): its prior heading is block 0's mean, not row
    0 alone, so a noisy first raw sample does not stay the heading prior of every start-window
    fit.  The end state equals the engine run on the block inputs from their own prior; with
    row 0's heading as that prior (the rule before 2026-12-21) it does not."""
    from magheading.estimation.engine import Engine
    from magheading.estimation.inputs import prepare_inputs
    from magheading.estimation.layout import HEADING
    from magheading.estimation.ratelimit import block_inputs, row_sources, run_rate_limited

    rec = _high_rate_record()
    df = rec.data.copy()
    df.loc[0, "mag_x_nT"] += 3000.0  # one bad first raw sample (a block mean divides it by 4)
    inputs = prepare_inputs(replace(rec, data=df))
    cfg = FilterConfig(start_window_s=30.0)
    engine = Engine(cfg)
    prior = engine.initial_state(inputs)
    st, _out, m = run_rate_limited(engine, prior, inputs, cfg.max_update_rate_hz)
    assert m == 4
    bi = block_inputs(inputs, row_sources(inputs, m).blocks, m)
    direct, _ = engine.run(engine.initial_state(bi), bi)
    np.testing.assert_allclose(st.x, direct.x, rtol=0, atol=1e-9)
    # the test can tell: the blocks run from row 0's prior end elsewhere
    from_row0, _ = engine.run(prior, bi)
    # (measured 2026-12-21: priors 2.1 deg apart, end states 0.0056 deg apart after the
    # 30-s window of this manoeuvring flight)
    assert abs(math.degrees(from_row0.x[HEADING] - direct.x[HEADING])) > 1e-3
