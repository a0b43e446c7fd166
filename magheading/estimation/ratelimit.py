"""Causal update-rate limit: the engine's updates on block means of a high-rate log.

A log sampled faster than ``FilterConfig.max_update_rate_hz`` (a 285-Hz MEMS IMU, say) is run
through the engine on **blocks** of ``m`` consecutive rows (:func:`block_factor`):

* the block's measurement is the mean of its rows with a usable magnetometer sample (finite,
  with attitude; a cleaner's sporadic NaN rows would otherwise lose whole blocks) and of their
  pitch and roll (roll averaged about the first of them, so ±180° does not average to 0);
* the heading, inclination and field increments of the rows are **summed** between the
  blocks' epochs (the mean over the rows averaged, where the mean measurement belongs): with
  ``c_j`` the increments summed from the end of the previous block to row ``j``, the block's
  epoch lies ``μ = mean_j c_j`` (over the rows averaged) after that end, its last row
  ``tail = c_{m−1} − μ`` after the epoch, and the interval from one epoch to the next is ``tail_{b−1} + μ_b`` (time, heading
  rate × time, known increments alike; the heading-rate input of the block is that turned
  angle divided by that time);
* the pitch- and roll-rate inputs of the lag term are those of the block's own interval,
  between the mean attitudes of the blocks (the rule of ``prepare_inputs``).

The first block starts at row 0 with no interval before it (``dt = 0``, as the first row).

Outputs are mapped back to **every** row, causally: the row that completes block ``b`` gets
the estimate after block ``b``; a row inside block ``b`` gets the estimate after block
``b − 1``; either propagated from that block's epoch to the row by the increments in between
(heading by the turned angle and −ΔD, less ``bias·Δt`` with the rate-bias state; inclination
and field by their known increments), with each σ grown by its random walk over the time in
between (and heading's by the turn noise over the angle turned).  Rows before the first block
is complete get the engine's update of row 0 alone, propagated the same way; that update is
not part of the state the blocks run on (row 0 enters once, in block 0).  The state the
blocks run on takes its prior heading from block 0's mean measurement
(:func:`heading_from_first_block`), not from row 0 alone.  ``nis`` is that of
the completing row's block update (NaN on the other rows, so the NIS tests see each update
once); ``gated``, ``warmup`` and the other per-update columns are those of the source block.

The block factor is decided at row 1 (from its interval, as the attitude smoother sizes its
window at the first positive interval); ``m = 1`` (a log at or below the limit, the limit off)
is the plain engine run, number for number.

One implementation for every path: :func:`run_rate_limited` (whole logs: ``estimate``),
the change followers (``estimate --filter switching|cusum|glr``, through :func:`row_sources`)
and :class:`BlockStream` (sample by sample: the live loop, checkpoints) call the same
:func:`row_deltas`, :func:`block_samples`, :func:`row_offsets` and :func:`propagate_rows`;
:func:`block_mean` is also the BROAD reader's block mean.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from ..frames import wrap_angle
from .config import FilterConfig
from .engine import Engine, FilterState, RunOutput, Sample, UpdateInfo
from .inputs import FieldPrior, FilterInputs
from .layout import FIELD, HEADING, INCLINATION, StateLayout
from .start import compensated_heading

__all__ = [
    "block_mean",
    "block_factor",
    "row_deltas",
    "BlockSamples",
    "RowSources",
    "heading_from_first_block",
    "row_sources",
    "block_inputs",
    "block_samples",
    "row_offsets",
    "propagate_rows",
    "run_rate_limited",
    "BlockStream",
]

# columns of the per-row deltas: time, turned angle (rate·dt), |rate·dt|, known increments
D_TIME, D_TURN, D_ABS_TURN = 0, 1, 2
D_INC = slice(3, 6)
N_DELTA = 6


def block_mean(x: np.ndarray, m: int, valid: np.ndarray | None = None) -> np.ndarray:
    """Means of consecutive blocks of ``m`` rows (a trailing partial block is dropped).

    Parameters
    ----------
    x : ndarray (N, ...)
    m : int
        Rows per block (≥ 1).
    valid : ndarray (N,) bool, optional
        Average only these rows of each block (a block without any: all its rows).

    Returns
    -------
    ndarray (N // m, ...)
        NaN where a row averaged is NaN.
    """
    m = int(m)
    if m < 1:
        raise ValueError(f"block of {m} rows: need at least 1")
    x = np.asarray(x)
    nb = len(x) // m
    xb = x[: nb * m].reshape(nb, m, *x.shape[1:])
    if valid is None:
        return xb.mean(axis=1)
    w = _block_weights(valid, m)
    w = w.reshape(nb, m, *([1] * (x.ndim - 1)))
    return np.where(w > 0, xb, 0.0).sum(axis=1) / w.sum(axis=1)


def _block_weights(valid: np.ndarray, m: int) -> np.ndarray:
    """(nb, m) 0/1 weights of the rows averaged (every row of a block without a valid one)."""
    nb = len(valid) // m
    w = np.asarray(valid, bool)[: nb * m].reshape(nb, m).copy()
    w[~w.any(axis=1)] = True
    return w.astype(float)


def block_factor(dt_s: float, max_rate_hz: float | None) -> int:
    """Rows per block for a sampling interval ``dt_s`` (s) and an update-rate limit (Hz).

    ``ceil(rate / max_rate_hz)``, so the update rate never exceeds the limit; 1 (no blocks)
    when the limit is off (None or 0), the interval is not positive or the rate is within the
    limit.
    """
    if not max_rate_hz or not (dt_s > 0 and math.isfinite(dt_s)):
        return 1
    return max(1, int(math.ceil((1.0 / dt_s) / float(max_rate_hz) - 1e-9)))


def row_deltas(rates_rad_s: np.ndarray, dt_s: np.ndarray, increments: np.ndarray) -> np.ndarray:
    """Per-row increments the blocks sum: ``[dt, rate·dt, |rate·dt|, ΔD-term, ΔI, ΔT]``.

    Parameters
    ----------
    rates_rad_s : ndarray (N, 3)
        Heading-rate input (column 0 used), rad/s.
    dt_s : ndarray (N,)
        Interval ending at each row, s.
    increments : ndarray (N, 3)
        Known increments of heading (−ΔD, rad), inclination (rad) and field (nT).

    Returns
    -------
    ndarray (N, 6)
    """
    rates = np.asarray(rates_rad_s, float).reshape(-1, 3)
    dt = np.asarray(dt_s, float).reshape(-1)
    turn = rates[:, 0] * dt
    out = np.empty((dt.size, N_DELTA))
    out[:, D_TIME] = dt
    out[:, D_TURN] = turn
    out[:, D_ABS_TURN] = np.abs(turn)
    out[:, D_INC] = np.asarray(increments, float).reshape(-1, 3)
    return out


@dataclass(frozen=True)
class BlockSamples:
    """Engine inputs of ``nb`` complete blocks (:func:`block_samples`).

    Attributes
    ----------
    mag_nT : ndarray (nb, 3)
    pitch_rad, roll_rad : ndarray (nb,)
    rates_rad_s : ndarray (nb, 3)
        Heading rate between the epochs; mean pitch and roll rates of the lag term.
    dt_s : ndarray (nb,)
        Time from the previous block's epoch (0 for the log's first block).
    increments : ndarray (nb, 3)
    tail : ndarray (nb, 6)
        Deltas (:func:`row_deltas` columns) from each block's epoch to its last row.
    att_after : ndarray (nb, 5)
        What the next block's lag-term rates need: mean pitch and roll (rad), their rates over
        the interval ending at this block's epoch (rad/s), and 1.0 if the block had a usable
        measurement (else 0.0).
    """

    mag_nT: np.ndarray
    pitch_rad: np.ndarray
    roll_rad: np.ndarray
    rates_rad_s: np.ndarray
    dt_s: np.ndarray
    increments: np.ndarray
    tail: np.ndarray
    att_after: np.ndarray


def block_samples(mag_nT: np.ndarray, pitch_rad: np.ndarray, roll_rad: np.ndarray,
                  rates_rad_s: np.ndarray, deltas: np.ndarray, m: int, tail_before: np.ndarray,
                  att_before: np.ndarray, first: bool) -> BlockSamples:
    """The engine samples of the complete blocks of ``m`` rows (module docstring).

    Parameters
    ----------
    mag_nT : ndarray (N, 3)
    pitch_rad, roll_rad : ndarray (N,)
    rates_rad_s : ndarray (N, 3)
    deltas : ndarray (N, 6)
        :func:`row_deltas` of the same rows.
    m : int
        Rows per block; the rows start a block (a trailing partial block is ignored).
    tail_before : ndarray (6,)
        Deltas from the previous block's epoch to the row before these (zeros at the log's
        start).
    att_before : ndarray (5,)
        The previous block's :attr:`BlockSamples.att_after` (zeros at the log's start).
    first : bool
        The first block is the log's first (no interval before it).
    """
    nb = len(deltas) // m
    mag = np.asarray(mag_nT, float)
    valid = np.all(np.isfinite(mag), axis=1)
    w = _block_weights(valid, m)
    roll = np.asarray(roll_rad, float)[: nb * m].reshape(nb, m)
    r0 = roll[np.arange(nb), np.argmax(w, axis=1)][:, None]  # first averaged row
    c = np.cumsum(np.asarray(deltas, float)[: nb * m].reshape(nb, m, N_DELTA), axis=1)
    mu = block_mean(c.reshape(nb * m, N_DELTA), m, valid)  # the epoch of the mean measurement
    tail = c[:, -1, :] - mu
    before = np.vstack([np.asarray(tail_before, float).reshape(1, N_DELTA), tail[:-1]])
    step = before + mu
    if first and nb:
        step[0] = 0.0
    dt = step[:, D_TIME]
    rates = np.empty((nb, 3))
    with np.errstate(invalid="ignore", divide="ignore"):
        rates[:, 0] = np.where(dt > 0, step[:, D_TURN] / np.where(dt > 0, dt, 1.0), 0.0)
    pitch_b = block_mean(pitch_rad, m, valid)
    roll_b = wrap_angle(r0[:, 0] + block_mean(wrap_angle(roll - r0).reshape(nb * m), m, valid))
    # lag-term rates: those of the block's own interval, between block means (as
    # prepare_inputs does between rows)
    ok = valid[: nb * m].reshape(nb, m).any(axis=1)
    prev = np.asarray(att_before, float).reshape(5)
    att = np.column_stack([pitch_b, roll_b, np.zeros((nb, 2)), ok.astype(float)])
    both = ok & np.r_[prev[4] > 0.5, ok[:-1]] & (dt > 0)
    pp = np.r_[prev[0], pitch_b[:-1]]
    rp = np.r_[prev[1], roll_b[:-1]]
    with np.errstate(invalid="ignore", divide="ignore"):
        att[:, 2] = np.where(both, wrap_angle(pitch_b - pp) / np.where(dt > 0, dt, 1.0), 0.0)
        att[:, 3] = np.where(both, wrap_angle(roll_b - rp) / np.where(dt > 0, dt, 1.0), 0.0)
    rates[:, 1:] = att[:, 2:4]
    if first and nb:
        rates[0, 1:] = 0.0
    rates[~np.isfinite(rates)] = 0.0
    return BlockSamples(
        mag_nT=np.ascontiguousarray(block_mean(mag, m, valid)),
        pitch_rad=np.ascontiguousarray(pitch_b), roll_rad=np.ascontiguousarray(roll_b),
        rates_rad_s=rates, dt_s=np.ascontiguousarray(dt),
        increments=np.ascontiguousarray(step[:, D_INC]), tail=tail, att_after=att)


def row_offsets(tail_before: np.ndarray, deltas: np.ndarray) -> np.ndarray:
    """Deltas from a block's epoch to each of the following rows.

    Parameters
    ----------
    tail_before : ndarray (nb, 6)
        From each block's epoch to its last row.
    deltas : ndarray (nb, k, 6)
        The ``k`` rows after each block's last row.

    Returns
    -------
    ndarray (nb, k, 6)
    """
    return np.asarray(tail_before, float)[:, None, :] + np.cumsum(deltas, axis=1)


def propagate_rows(x: np.ndarray, sigma: np.ndarray, offsets: np.ndarray,
                   config: FilterConfig) -> tuple[np.ndarray, np.ndarray]:
    """Estimates and σ carried from a block's epoch over ``offsets`` (module docstring).

    Parameters
    ----------
    x, sigma : ndarray (R, n)
        Source estimate and σ per row (engine units: rad, nT).
    offsets : ndarray (R, 6)
        :func:`row_offsets` per row.
    config : FilterConfig
        Random-walk intensities (``q_rate``, ``heading_turn_q``) and layout.

    Returns
    -------
    x, sigma : ndarray (R, n)
        New arrays.
    """
    lay: StateLayout = config.layout
    off = np.asarray(offsets, float).reshape(-1, N_DELTA)
    xo = np.array(x, dtype=float)
    dt = off[:, D_TIME]
    psi = xo[:, HEADING] + off[:, D_TURN] + off[:, 3]
    if lay.yaw_rate_bias:
        psi = psi - xo[:, lay.bias_index] * dt
    if lay.yaw_rate_scale:
        psi = psi + xo[:, lay.scale_index] * off[:, D_TURN]
    xo[:, HEADING] = wrap_angle(psi)
    xo[:, INCLINATION] += off[:, 4]
    xo[:, FIELD] += off[:, 5]
    var = np.asarray(sigma, float) ** 2 + np.maximum(dt, 0.0)[:, None] * config.q_rate[None, :]
    var[:, HEADING] += config.heading_turn_q * off[:, D_ABS_TURN]
    if lay.yaw_rate_scale:
        # the scale's σ times the angle turned since the epoch (its correlation with the
        # heading is not carried in σ; over one block both are a small share of the variance)
        var[:, HEADING] += (np.asarray(sigma, float)[:, lay.scale_index] * off[:, D_TURN]) ** 2
    return xo, np.sqrt(var)


def block_inputs(inputs: FilterInputs, bs: BlockSamples, m: int) -> FilterInputs:
    """The blocks as :class:`FilterInputs` (time = block epoch; prior and INS yaw of the last
    row of each block, the values the increments end at)."""
    nb = len(bs.dt_s)
    last = np.arange(nb) * m + (m - 1)
    pr = inputs.prior
    prior = FieldPrior(pr.declination_rad[last], pr.inclination_rad[last], pr.total_nT[last],
                       pr.model, None if pr.declination_sigma_rad is None
                       else pr.declination_sigma_rad[last])
    return FilterInputs(
        time_s=block_mean(inputs.time_s, m), dt_s=bs.dt_s, mag_nT=bs.mag_nT,
        pitch_rad=bs.pitch_rad, roll_rad=bs.roll_rad, rates_rad_s=bs.rates_rad_s,
        increments=bs.increments, prior=prior,
        ins_yaw_rad=None if inputs.ins_yaw_rad is None else inputs.ins_yaw_rad[last],
        notes=inputs.notes)


def run_rate_limited(engine: Engine, state: FilterState, inputs: FilterInputs,
                     max_rate_hz: float | None) -> tuple[FilterState, RunOutput, int]:
    """Run a whole log from ``state`` (its prior, untouched) under the update-rate limit.

    Parameters
    ----------
    engine : Engine
    state : FilterState
        The state before row 0 (:meth:`Engine.initial_state`).
    inputs : FilterInputs
    max_rate_hz : float or None
        Update-rate limit, Hz (None or 0: off).

    Returns
    -------
    state : FilterState
        After the last complete block (the rows of a trailing partial block are outputs only).
    output : RunOutput
        One row per input row.
    m : int
        Rows per block (1: the plain engine run).
    """
    n = len(inputs)
    m = block_factor(float(inputs.dt_s[1]) if n > 1 else 0.0, max_rate_hz)
    if m == 1:
        st, out = engine.run(state, inputs)
        return st, out, 1
    _, out0 = engine.run(state, inputs, 0, 1)  # row 0 alone: the rows before block 0 ends
    rows = row_sources(inputs, m)
    bout = None
    st = state.copy()
    if len(rows.blocks.dt_s):
        bi = block_inputs(inputs, rows.blocks, m)
        st = heading_from_first_block(state, engine.config, bi.mag_nT[0],
                                      float(bi.pitch_rad[0]), float(bi.roll_rad[0]))
        bout = engine.run_into(st, bi)

    def blk(name: str) -> np.ndarray | None:
        return None if bout is None else getattr(bout, name)

    res = RunOutput.empty(n, engine.layout.size)
    res.x[:], res.sigma[:] = rows.carry(out0.x, out0.sigma, blk("x"), blk("sigma"),
                                        engine.config)
    for name in ("gated", "warmup", "att", "noise"):
        getattr(res, name)[:] = rows.take(getattr(out0, name), blk(name))
    for name in ("nis", "loglik"):
        getattr(res, name)[:] = rows.per_update(getattr(out0, name), blk(name))
    return st, res, m


def heading_from_first_block(state: FilterState, config: FilterConfig, mag_nT: np.ndarray,
                             pitch_rad: float, roll_rad: float) -> FilterState:
    """The state the blocks of a log start from: the prior before row 0 (``state``, not
    modified) with its heading taken from the first block's mean measurement instead of row
    0's alone.

    The prior's heading is the first measurement compensated with the prior coefficients
    (:func:`~.start.initial_state`); at a high rate one raw sample is far noisier than the
    block means the filter then runs on, and that sample stays the heading prior of every
    start-window fit.  Causal: the blocks' state is first used at the row that completes block
    0, which has seen all its samples (the rows before it keep the update of row 0 alone).
    Measured 2026-12-21 on BROAD 03 at the full 285.7 Hz: with row 0 alone the first 50 s sat
    +1.5 to +4.4 deg off (up to 38 deg in the first 10 s, against -0.4 to +0.9 deg for the same
    trial read at 28.6 Hz), which moved the trial's one-offset score.  A finite measurement and
    attitude are needed; otherwise ``state`` is returned as it is.
    """
    st = state.copy()
    if config.init_samples != 1:
        return st  # a prior already averaged over samples (non-causal by the user's choice)
    mag = np.asarray(mag_nT, float)
    if not (np.all(np.isfinite(mag)) and math.isfinite(pitch_rad) and math.isfinite(roll_rad)):
        return st
    psi = float(compensated_heading(mag[None, :], np.array([pitch_rad]), np.array([roll_rad]),
                                    np.asarray(config.induced_prior, float).reshape(3, 3),
                                    np.asarray(config.permanent_prior_nT, float))[0])
    if not math.isfinite(psi):
        return st
    st.x[HEADING] = psi
    st.x_lin[HEADING] = psi
    if st.prior_x is not None:
        st.prior_x[HEADING] = psi
    return st


@dataclass(frozen=True)
class RowSources:
    """Where each row of a rate-limited run takes its estimate from (:func:`row_sources`).

    Attributes
    ----------
    blocks : BlockSamples
        The engine samples of the complete blocks.
    source : ndarray (N,) int
        −1: the engine's update of row 0 alone; ``b ≥ 0``: block ``b``.
    offsets : ndarray (N, 6)
        Deltas from the source's epoch to the row (:func:`propagate_rows`).
    completes : ndarray (N,) bool
        The row completes its block (its own update: ``nis`` is shown there only).
    """

    blocks: BlockSamples
    source: np.ndarray
    offsets: np.ndarray
    completes: np.ndarray

    def take(self, first: np.ndarray, blocks: np.ndarray | None) -> np.ndarray:
        """Per row, the value of its source: ``first`` (1, …) is row 0's own update,
        ``blocks`` (nb, …) the blocks' (None: no complete block)."""
        a = np.asarray(first)
        return (np.concatenate([a, blocks]) if blocks is not None else a)[self.source + 1]

    def carry(self, first_x: np.ndarray, first_sigma: np.ndarray, x: np.ndarray | None,
              sigma: np.ndarray | None, config: FilterConfig) -> tuple[np.ndarray, np.ndarray]:
        """Estimates and σ of every row: its source's, propagated to it
        (:func:`propagate_rows`)."""
        return propagate_rows(self.take(first_x, x), self.take(first_sigma, sigma),
                              self.offsets, config)

    def per_update(self, first: np.ndarray, blocks: np.ndarray | None) -> np.ndarray:
        """A per-update value (``nis``, ``loglik``) on the rows that complete a block and on
        row 0, NaN elsewhere (each update is seen once)."""
        out = np.where(self.completes, self.take(first, blocks), np.nan)
        out[0] = np.asarray(first)[0]
        return out


def row_sources(inputs: FilterInputs, m: int) -> RowSources:
    """The blocks of ``m`` rows of a whole log and the source of every row (module
    docstring): the row completing block ``b`` takes block ``b``, a row inside it block
    ``b − 1``, rows of a trailing partial block the last block, and the rows of block 0
    before its last the update of row 0 alone.  :func:`run_rate_limited` and the
    change-following filters (:func:`~.switching.estimate_changes`) map their outputs with
    it."""
    n = len(inputs)
    deltas = row_deltas(inputs.rates_rad_s, inputs.dt_s, inputs.increments)
    bs = block_samples(inputs.mag_nT, inputs.pitch_rad, inputs.roll_rad, inputs.rates_rad_s,
                       deltas, m, np.zeros(N_DELTA), np.zeros(5), True)
    nb = len(bs.dt_s)
    src = np.empty(n, dtype=np.int64)
    off = np.empty((n, N_DELTA))
    full = nb * m
    if nb:
        blk = np.arange(full).reshape(nb, m)
        before = np.vstack([np.zeros((1, N_DELTA)), bs.tail[:-1]])
        inner = row_offsets(before, deltas[:full].reshape(nb, m, N_DELTA))
        src[blk] = np.arange(nb)[:, None] - 1
        off[:full] = inner.reshape(full, N_DELTA)
        src[blk[:, -1]] = np.arange(nb)
        off[blk[:, -1]] = bs.tail
    if full < n:
        tail = bs.tail[-1:] if nb else np.zeros((1, N_DELTA))
        src[full:] = nb - 1
        off[full:] = row_offsets(tail, deltas[None, full:])[0]
    done = np.zeros(n, bool)
    done[m - 1: full: m] = True
    return RowSources(bs, src, off, done)


def _held_info(src: UpdateInfo, x: np.ndarray, sigma: np.ndarray) -> UpdateInfo:
    """The record of a row without its own update: the source's flags, no innovation."""
    return UpdateInfo(False, src.gated, math.nan, math.nan, src.att_jac.copy(), x, sigma)


class BlockStream:
    """The update-rate limit sample by sample (the live loop's and checkpoints' path).

    Parameters
    ----------
    engine : Engine
    state : FilterState
        The state before the first row (the stream owns it from here: :attr:`state`).
    start_of_log : bool
        The first row is the log's first (no interval before it).  False when a state is
        carried across an interruption: the first block then also propagates over the first
        row's interval, from the state taken as that of the row before.

    Notes
    -----
    :meth:`advance` gives, row by row, what :func:`run_rate_limited` gives for the whole log
    (the same functions on the same rows).  :attr:`state` is the engine state after the last
    complete block; :meth:`to_dict` / :meth:`restore` save and restore everything else.
    """

    def __init__(self, engine: Engine, state: FilterState, start_of_log: bool = True) -> None:
        self.engine = engine
        self.start_of_log = bool(start_of_log)
        self.config = engine.config
        self.max_rate_hz = getattr(self.config, "max_update_rate_hz", None)
        self.state = state
        self.m: int | None = None  # rows per block, decided at row 1
        self.rows = 0
        self._row0: FilterState | None = None  # state after row 0 alone (until m is known)
        self._buf: list[np.ndarray] = []  # rows of the open block: mag3 pitch roll rates3 d6
        self._tail = np.zeros(N_DELTA)
        self._att = np.zeros(5)
        self._blocks = 0
        self._src: UpdateInfo | None = None  # the last completed block's (or row 0's) record
        self._src_warm = False
        self._first = np.zeros(9 + N_DELTA)  # row 0 (it opens block 0 once m is known)

    @property
    def block_rows(self) -> int | None:
        """Rows per block (None before row 1; 1: plain engine steps)."""
        return self.m

    def advance(self, sample: Sample) -> tuple[UpdateInfo, bool]:
        """One row; returns its record (``x``, ``sigma`` are the row's output) and whether the
        row's output belongs to the start window."""
        k = self.rows
        self.rows += 1
        if k == 0:
            warm = self.state.in_start_window
            self._row0 = self.state.copy()
            self._first = self._row_vector(sample)
            info = self.engine.advance(self._row0, sample)
            self._src, self._src_warm = info, warm
            return info, warm
        if self.m is None:
            self.m = block_factor(float(sample.dt_s), self.max_rate_hz)
            if self.m == 1:
                assert self._row0 is not None
                self.state = self._row0
                self._row0 = None
                self._src = None
            else:
                self._buf.append(self._first)
        if self.m == 1:
            warm = self.state.in_start_window
            return self.engine.advance(self.state, sample), warm
        self._row0 = None
        self._buf.append(self._row_vector(sample))
        rows = np.vstack(self._buf)
        assert self._src is not None
        if len(rows) < self.m:
            off = row_offsets(self._tail[None, :], rows[None, :, 9:])[0, -1]
            x, s = propagate_rows(self._src.x[None, :], self._src.sigma[None, :], off,
                                  self.config)
            return _held_info(self._src, x[0], s[0]), self._src_warm
        bs = block_samples(rows[:, 0:3], rows[:, 3], rows[:, 4], rows[:, 5:8], rows[:, 9:],
                           self.m, self._tail, self._att,
                           self._blocks == 0 and self.start_of_log)
        self._buf = []
        if self._blocks == 0 and self.start_of_log:
            # the prior's heading from the first block's mean (as run_rate_limited)
            self.state = heading_from_first_block(self.state, self.config, bs.mag_nT[0],
                                                  float(bs.pitch_rad[0]),
                                                  float(bs.roll_rad[0]))
        self._blocks += 1
        warm = self.state.in_start_window
        info = self.engine.advance(self.state, Sample(
            bs.mag_nT[0], float(bs.pitch_rad[0]), float(bs.roll_rad[0]), bs.rates_rad_s[0],
            float(bs.dt_s[0]), bs.increments[0]))
        self._tail = bs.tail[0].copy()
        self._att = bs.att_after[0].copy()
        self._src, self._src_warm = info, warm
        x, s = propagate_rows(info.x[None, :], info.sigma[None, :], self._tail, self.config)
        return replace(info, x=x[0], sigma=s[0]), warm

    def run_into(self, inputs: FilterInputs, start: int = 0,
                 stop: int | None = None) -> RunOutput:
        """Rows ``start … stop−1`` of ``inputs`` through :meth:`advance` (in place).

        Once the block factor is known to be 1 the rows go to :meth:`Engine.run_into` in one
        call (the same numbers, faster).

        Returns
        -------
        RunOutput
            ``stop − start`` rows, as :func:`run_rate_limited` gives them.
        """
        stop = len(inputs) if stop is None else int(stop)
        lay = self.engine.layout
        out = RunOutput.empty(stop - start, lay.size)
        k = start
        while k < stop:
            if self.m == 1:
                rest = self.engine.run_into(self.state, inputs, k, stop)
                for name in ("x", "sigma", "nis", "gated", "loglik", "warmup", "att", "noise"):
                    getattr(out, name)[k - start:] = getattr(rest, name)
                self.rows += stop - k
                break
            info, warm = self.advance(Sample.from_inputs(inputs, k))
            i = k - start
            out.x[i], out.sigma[i] = info.x, info.sigma
            out.nis[i], out.gated[i], out.loglik[i] = info.nis, info.gated, info.loglik
            out.warmup[i] = warm
            out.att[i] = info.att_jac
            k += 1
        return out

    @staticmethod
    def _row_vector(sample: Sample) -> np.ndarray:
        """One row as the stream keeps it: mag(3) pitch roll rates(3) spare deltas(6)."""
        d = row_deltas(np.asarray(sample.rates_rad_s, float)[None, :],
                       np.array([float(sample.dt_s)]),
                       np.asarray(sample.increments, float)[None, :])[0]
        v = np.empty(9 + N_DELTA)
        v[0:3] = sample.mag_nT
        v[3], v[4] = sample.pitch_rad, sample.roll_rad
        v[5:8] = sample.rates_rad_s
        v[8] = 0.0
        v[9:] = d
        return v

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready state of the stream (the engine state included)."""
        def info_d(i: UpdateInfo | None) -> Any:
            if i is None:
                return None
            return {"gated": bool(i.gated), "att": i.att_jac.tolist(), "x": i.x.tolist(),
                    "sigma": i.sigma.tolist()}

        return {"filter": self.state.to_dict(), "m": self.m, "rows": self.rows,
                "row0": None if self._row0 is None else self._row0.to_dict(),
                "first": None if self.rows == 0 else self._first.tolist(),
                "buf": [b.tolist() for b in self._buf], "tail": self._tail.tolist(),
                "att": self._att.tolist(), "start_of_log": self.start_of_log,
                "blocks": self._blocks, "src": info_d(self._src),
                "src_warm": bool(self._src_warm)}

    def restore(self, d: dict[str, Any]) -> None:
        """Inverse of :meth:`to_dict`."""
        self.state = FilterState.from_dict(d["filter"])
        self.m = None if d.get("m") is None else int(d["m"])
        self.rows = int(d["rows"])
        self._row0 = None if d.get("row0") is None else FilterState.from_dict(d["row0"])
        if d.get("first") is not None:
            self._first = np.asarray(d["first"], float)
        self._buf = [np.asarray(b, float) for b in d.get("buf", [])]
        self._tail = np.asarray(d["tail"], float)
        self._att = np.asarray(d["att"], float)
        self.start_of_log = bool(d.get("start_of_log", True))
        self._blocks = int(d["blocks"])
        s = d.get("src")
        self._src = None if s is None else UpdateInfo(
            False, bool(s["gated"]), math.nan, math.nan, np.asarray(s["att"], float),
            np.asarray(s["x"], float), np.asarray(s["sigma"], float))
        self._src_warm = bool(d.get("src_warm", False))


def run_filter_limited(inputs: FilterInputs, config: FilterConfig) -> tuple[Any, int]:
    """:func:`~.ekf.run_filter` under ``config.max_update_rate_hz`` (whole log).

    Returns
    -------
    result : FilterResult
        One row per input row.
    m : int
        Rows per block (1: the limit was not applied).
    """
    from .ekf import FilterResult

    engine = Engine(config)
    state, out, m = run_rate_limited(engine, engine.initial_state(inputs), inputs,
                                     config.max_update_rate_hz)
    notes = list(inputs.notes)
    if m > 1:
        notes.append(f"update rate limited to {update_rate_hz(inputs, m):.4g} Hz (block means "
                     f"of {m} samples)")
    if state.in_start_window:
        notes.append("log shorter than the start window: plain EKF output only")
    return FilterResult.from_run(engine.layout, out, state, tuple(notes)), m


def update_rate_hz(inputs: FilterInputs, m: int) -> float:
    """Measurement-update rate of a run with ``m`` rows per block, Hz (from row 1's interval,
    where the block factor is decided; NaN when unknown)."""
    dt = float(inputs.dt_s[1]) if len(inputs) > 1 else 0.0
    return 1.0 / (m * dt) if dt > 0 else math.nan
