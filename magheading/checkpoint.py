"""Checkpoint and resume of long estimation runs (issue 7, item 4).

:func:`estimate_checkpointed` runs the same filter as :func:`magheading.estimation.api.estimate`
in chunks and, after every chunk, stores in ``checkpoint_dir``

``manifest.json``
    A fingerprint of the filter inputs and of the options (a directory is never reused for
    another log or other settings: that raises :class:`CheckpointError`).
``part-<first>-<end>.npz``
    The finished output rows ``first … end−1`` (every output column, NumPy arrays, no pickles).
``state.json``
    The engine's whole :class:`~magheading.estimation.engine.FilterState` after row ``end−1``
    (mean, covariance, anchor, mode, counters, attitude smoother, start window) and the list of
    finished parts.

Every file is written to a temporary name and renamed into place (atomic on POSIX), the part
before the state that lists it, so a run killed at any instant leaves a consistent checkpoint:
at worst one unlisted part, which the next run deletes and recomputes.  Calling the function
again with the same arguments resumes after the last listed part, and the final table is the
same, bit for bit, as that of an uninterrupted run: the chunks are runs of the same engine over
a state that holds everything that evolves, and the state round-trips through JSON exactly.

The fixed-coefficient baselines (``swing``, ``batch``) fit the whole log at once; they are run in
one piece and only their finished output is stored.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from .record import FlightRecord

__all__ = ["CheckpointError", "CheckpointInfo", "estimate_checkpointed", "read_checkpoint"]

_FORMAT = 2


class CheckpointError(ValueError):
    """A checkpoint directory that cannot be used for this run (names the directory and why)."""


@dataclass(frozen=True)
class CheckpointInfo:
    """What a checkpoint directory holds.

    Attributes
    ----------
    directory : Path
    rows_done : int
        Finished output rows.
    rows_total : int
        Rows of the log.
    parts : tuple of str
        Finished part files, in row order.
    complete : bool
    """

    directory: Path
    rows_done: int
    rows_total: int
    parts: tuple[str, ...]
    complete: bool


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def _atomic_write_json(path: Path, obj: Any) -> None:
    _atomic_write_bytes(path, json.dumps(obj, indent=1).encode())


def _write_part(path: Path, frame: pd.DataFrame) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as fh:
        np.savez(fh, **{f"c{i:03d}": frame[c].to_numpy() for i, c in enumerate(frame.columns)},
                 columns=np.array(list(frame.columns), dtype=str))
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def _read_part(path: Path) -> pd.DataFrame:
    try:
        with np.load(path, allow_pickle=False) as z:
            cols = [str(c) for c in z["columns"]]
            return pd.DataFrame({c: z[f"c{i:03d}"] for i, c in enumerate(cols)})
    except (OSError, ValueError, KeyError) as exc:
        raise CheckpointError(f"{path}: unreadable checkpoint part ({exc})") from exc


def _fingerprint(inputs: Any, options: Any, config: Any) -> str:
    h = hashlib.sha256()
    for arr in (inputs.time_s, inputs.mag_nT, inputs.pitch_rad, inputs.roll_rad,
                inputs.rates_rad_s, inputs.increments, inputs.prior.declination_rad,
                inputs.prior.inclination_rad, inputs.prior.total_nT):
        h.update(np.ascontiguousarray(arr, dtype=float).tobytes())
    if inputs.ins_yaw_rad is not None:
        h.update(np.ascontiguousarray(inputs.ins_yaw_rad, dtype=float).tobytes())
    h.update(repr(config).encode())
    h.update(options.kind.value.encode())
    return h.hexdigest()


def read_checkpoint(checkpoint_dir: str | Path) -> CheckpointInfo:
    """Summary of a checkpoint directory (:class:`CheckpointError` if it holds none)."""
    d = Path(checkpoint_dir)
    state_path = d / "state.json"
    if not (d / "manifest.json").exists():
        raise CheckpointError(f"{d}: no checkpoint (manifest.json missing)")
    manifest = json.loads((d / "manifest.json").read_text())
    if not state_path.exists():
        return CheckpointInfo(d, 0, int(manifest["rows"]), (), False)
    st = json.loads(state_path.read_text())
    return CheckpointInfo(d, int(st["next_row"]), int(manifest["rows"]), tuple(st["parts"]),
                          bool(st.get("complete", False)))


def estimate_checkpointed(
    record: FlightRecord,
    options: Any = None,
    checkpoint_dir: str | Path = "checkpoint",
    every_s: float = 60.0,
    progress: Callable[[int, int], None] | None = None,
) -> Any:
    """Estimate like :func:`~magheading.estimation.api.estimate`, checkpointing as it goes.

    Parameters
    ----------
    record : FlightRecord
    options : EstimateOptions, optional
    checkpoint_dir : str or Path
        Directory of the checkpoint (created; resumed when it holds one of the same run).
    every_s : float
        Log time between checkpoints, s (> 0).
    progress : callable, optional
        ``progress(rows_done, rows_total)`` after each checkpoint.  An exception raised by it
        stops the run; the checkpoint written just before is kept.

    Returns
    -------
    EstimateOutput
        Same table and summary as :func:`~magheading.estimation.api.estimate` (``result`` is
        ``None``); ``summary["checkpoint"]`` tells from which row the run resumed.

    Raises
    ------
    CheckpointError
        The directory holds a checkpoint of another log or other options, or a damaged one.
    """
    from .estimation.api import (
        EstimateOptions,
        EstimateOutput,
        EstimatorKind,
        estimate,
        estimate_summary,
    )
    from .estimation.config import FilterKind
    from .estimation.engine import Engine, FilterState
    from .estimation.inputs import prepare_inputs, slice_inputs
    from .estimation.output import estimate_frame
    from .estimation.ratelimit import BlockStream

    if not (np.isfinite(every_s) and every_s > 0):
        raise ValueError(f"every_s must be a positive number of seconds, got {every_s!r}")
    opt = options or EstimateOptions()
    d = Path(checkpoint_dir)
    d.mkdir(parents=True, exist_ok=True)
    inputs = prepare_inputs(record, site=opt.site, field_model=opt.field_model,
                            anomaly=opt.anomaly, axis_map=opt.axis_map)
    filtered = opt.kind in (EstimatorKind.ANCHORED, EstimatorKind.EKF)
    kind = FilterKind.ANCHORED if opt.kind is EstimatorKind.ANCHORED else FilterKind.EKF
    cfg = replace(opt.config, kind=kind)
    N = len(inputs)
    fp = _fingerprint(inputs, opt, cfg)
    man_path, state_path = d / "manifest.json", d / "state.json"
    if man_path.exists():
        try:
            manifest = json.loads(man_path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise CheckpointError(f"{man_path}: unreadable ({exc})") from exc
        if manifest.get("fingerprint") != fp or int(manifest.get("rows", -1)) != N:
            raise CheckpointError(
                f"{d}: holds a checkpoint of another log or other options "
                f"(rows {manifest.get('rows')} vs {N}); use an empty directory or delete it")
    else:
        _atomic_write_json(man_path, {"format": _FORMAT, "fingerprint": fp, "rows": N,
                                      "estimator": opt.kind.value})
    state: dict[str, Any] = {"next_row": 0, "parts": [], "complete": False}
    if state_path.exists():
        try:
            state = json.loads(state_path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise CheckpointError(f"{state_path}: unreadable ({exc})") from exc
    for p in d.glob("part-*.npz"):  # written but never listed: the run stopped in between
        if p.name not in state["parts"]:
            p.unlink()
    resumed_from = int(state["next_row"])

    def commit(first: int, end: int, frame: pd.DataFrame, st: dict[str, Any]) -> None:
        name = f"part-{first:09d}-{end:09d}.npz"
        _write_part(d / name, frame)
        state.update(st, next_row=end, parts=[*state["parts"], name], complete=end >= N)
        _atomic_write_json(state_path, state)
        if progress is not None:
            progress(end, N)

    notes = list(inputs.notes)
    if not filtered:
        if not state["complete"]:
            frame = estimate(record, opt).frame
            commit(0, N, frame, {})
    else:
        engine = Engine(cfg)
        dt = inputs.dt_s
        dt_med = float(np.median(dt[1:])) if N > 1 else 1.0
        chunk = max(1, int(round(every_s / dt_med))) if dt_med > 0 else N
        # the engine through the update-rate limit's stream (FilterConfig.max_update_rate_hz):
        # the rows of estimate, whatever the chunks
        if resumed_from == 0:
            stream = BlockStream(engine, engine.initial_state(inputs))
        else:
            try:
                stream = BlockStream(engine, FilterState.from_dict(state["filter"]))
                if state.get("stream") is not None:
                    stream.restore(state["stream"])
                else:  # saved before the limit: every row was one engine step
                    stream.m, stream.rows = 1, resumed_from
            except (KeyError, ValueError) as exc:
                raise CheckpointError(f"{state_path}: damaged filter state ({exc})") from exc
        k = resumed_from
        while k < N:
            e = min(k + chunk, N)
            out = stream.run_into(inputs, k, e)
            frame = estimate_frame(slice_inputs(inputs, slice(k, e)), engine.layout, out.x,
                                   out.sigma, out.nis, out.gated, out.warmup)
            commit(k, e, frame, {"filter": stream.state.to_dict(), "stream": stream.to_dict()})
            k = e
        fs = stream.state
        if kind is FilterKind.ANCHORED and fs.in_start_window:
            notes.append("log shorter than the start window: plain EKF output only")
    frame = pd.concat([_read_part(d / p) for p in state["parts"]], ignore_index=True)
    if len(frame) != N:
        raise CheckpointError(f"{d}: parts hold {len(frame)} rows for a log of {N}")
    summary = estimate_summary(opt, inputs, frame, notes)
    if filtered and stream.m is not None and stream.m > 1:
        from .estimation.ratelimit import update_rate_hz

        summary["update_rate_hz"] = update_rate_hz(inputs, stream.m)
        summary["update_block_samples"] = stream.m
    summary["checkpoint"] = {"directory": str(d), "resumed_from_row": resumed_from,
                             "parts": len(state["parts"])}
    return EstimateOutput(frame, summary, inputs, None)
