"""Heading filters: the paper's 15-state EKF and the default anchored (first-estimate) filter.

Both are :class:`~.engine.Engine` runs; this module is their whole-log and streaming front:

``FilterKind.EKF``
    The discrete EKF of the paper: Jacobians at the current estimate.  Known to be overconfident
    when it starts far from the truth (false observability, SPEC §3).
``FilterKind.ANCHORED`` (default)
    Collects a start window; at its end (``start_window_s``) it fits the window by
    Gauss–Newton MAP with all residuals linearized at one point (multi-start in heading) and
    carries on causally with the Jacobians of the parameter blocks anchored at that fit
    (first-estimate Jacobians: the unobservable directions stay fixed, so the filter gains no
    spurious information in them).  Inside the start window the window so far is refitted at
    the times of ``FilterConfig.window_fit_times_s`` and the filter continues anchored at each
    fit; the rows before the first refit are anchored at the prior
    (``FilterConfig.window_first_estimate``; off: the plain EKF's).

Streaming (:class:`HeadingFilter`) and batch (:func:`run_filter`) run the same engine, so a log
fed sample by sample gives the same estimates as the batch run.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from .attitude import jacobian_attitude
from .config import FilterConfig, FilterKind
from .engine import Engine, FilterState, RunOutput, Sample
from .inputs import FilterInputs
from .layout import StateLayout
from .start import initial_state

__all__ = [
    "FilterKind",
    "FilterConfig",
    "FilterState",
    "FilterResult",
    "HeadingFilter",
    "initial_state",
    "run_filter",
    "jacobian_attitude",
    "with_kind",
]


@dataclass(frozen=True)
class FilterResult:
    """Output of :func:`run_filter`: one row per input sample.

    Attributes
    ----------
    layout : StateLayout
    x : ndarray (N, n)
        Estimates after each sample's update (heading wrapped).
    sigma : ndarray (N, n)
        Square roots of the covariance diagonal.
    nis : ndarray (N,)
        Normalized innovation squared (NaN where no measurement was used).
    gated : ndarray (N,) bool
        Measurement rejected (gate, NaN input or non-PD innovation covariance).
    warmup : ndarray (N,) bool
        Sample belongs to the start window (outputs from the plain EKF).
    final_state : FilterState
    notes : tuple of str
    loglik : ndarray (N,)
        Log-likelihood of each innovation (NaN without a measurement).
    """

    layout: StateLayout
    x: np.ndarray
    sigma: np.ndarray
    nis: np.ndarray
    gated: np.ndarray
    warmup: np.ndarray
    final_state: FilterState
    notes: tuple[str, ...] = field(default_factory=tuple)
    loglik: np.ndarray | None = None

    @classmethod
    def from_run(cls, layout: StateLayout, out: RunOutput, state: FilterState,
                 notes: tuple[str, ...] = ()) -> FilterResult:
        return cls(layout, out.x, out.sigma, out.nis, out.gated, out.warmup, state, notes,
                   out.loglik)


class HeadingFilter:
    """Streaming heading filter: one sample in, estimate out (the engine's streaming path).

    Parameters
    ----------
    config : FilterConfig
    x0, P0 : ndarray
        Prior (see :func:`~.start.initial_state`).

    Notes
    -----
    ``step`` leaves the previous :attr:`state` object untouched (a new :class:`FilterState` is
    made per step), so callers may keep old states; assigning :attr:`state` (for example from
    :meth:`FilterState.from_dict`) resumes from it.
    """

    def __init__(self, config: FilterConfig, x0: np.ndarray, P0: np.ndarray) -> None:
        self.config = config
        self.engine = Engine(config)
        self.layout = self.engine.layout
        self.state = self.engine.state_from_prior(x0, P0)

    def step(
        self,
        z_nT: np.ndarray,
        pitch_rad: float,
        roll_rad: float,
        rates_rad_s: np.ndarray,
        dt_s: float,
        increments: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, float, bool]:
        """Process one sample; returns ``(x, sigma, nis, gated)`` (new arrays)."""
        inc = np.zeros(3) if increments is None else np.asarray(increments, float)
        self.state, info = self.engine.step(self.state, Sample(
            np.asarray(z_nT, float), float(pitch_rad), float(roll_rad),
            np.asarray(rates_rad_s, float), float(dt_s), inc))
        return info.x, info.sigma, info.nis, info.gated


def run_filter(inputs: FilterInputs, config: FilterConfig | None = None) -> FilterResult:
    """Run a heading filter over a whole log (the engine's batch path).

    Parameters
    ----------
    inputs : FilterInputs
        From :func:`~.inputs.prepare_inputs`.
    config : FilterConfig, optional
        Defaults to ``FilterConfig()`` (anchored filter).

    Returns
    -------
    FilterResult
    """
    engine = Engine(config)
    state, out = engine.run(engine.initial_state(inputs), inputs)
    notes = list(inputs.notes)
    if state.in_start_window:
        notes.append("log shorter than the start window: plain EKF output only")
    return FilterResult.from_run(engine.layout, out, state, tuple(notes))


def with_kind(config: FilterConfig, kind: FilterKind) -> FilterConfig:
    """Copy of ``config`` with another filter kind."""
    return replace(config, kind=kind)
