"""Named state layout of the heading estimators.

The paper's state is ``[ψ_m, I, T, a, b, c, d, e, f, g, h, k, P, Q, R]`` (15 states).  Optional
blocks extend it: ``yaw_rate_bias`` (bias of the heading-rate input, rad/s — with it the filter
outputs a corrected INS heading), ``yaw_rate_scale`` (scale-factor error of the heading-rate
input, unit 1: the heading moves by ``(1 + s)`` times the input's increment), ``lag``
(fluxgate first-order time constant, s), ``eddy`` (the 3×3 eddy-current matrix of the
Tolles–Lawson model, s: the field ``E·ḣ_E`` proportional to the body-frame rate of change of the
Earth field, row-major ``E_xx, E_xy, … E_zz``) and ``attitude_error`` (the slowly varying errors
of the attitude reference's pitch and roll, rad: first-order Gauss–Markov states).

Code never indexes the state with bare numbers: it uses :class:`StateLayout` slices or the
module constants below (the fixed positions of the 15 core states).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Block", "StateLayout", "CORE_LABELS", "CORE_UNITS", "EDDY_LABELS"]

# Fixed positions of the core states; optional blocks come after them.
HEADING = 0
INCLINATION = 1
FIELD = 2
INDUCED = slice(3, 12)
PERMANENT = slice(12, 15)
N_CORE = 15

CORE_LABELS: tuple[str, ...] = (
    "heading_mag",
    "inclination",
    "field",
    "a", "b", "c", "d", "e", "f", "g", "h", "k",
    "P", "Q", "R",
)
CORE_UNITS: tuple[str, ...] = ("rad", "rad", "nT", *(["1"] * 9), "nT", "nT", "nT")
#: Eddy-current matrix entries, row-major (row: sensor axis of the field, column: axis of the
#: Earth field's rate of change).
EDDY_LABELS: tuple[str, ...] = tuple(f"E_{r}{c}" for r in "xyz" for c in "xyz")


@dataclass(frozen=True)
class Block:
    """A contiguous block of the state vector."""

    name: str
    start: int
    labels: tuple[str, ...]
    units: tuple[str, ...]

    @property
    def size(self) -> int:
        return len(self.labels)

    @property
    def slice(self) -> slice:
        return slice(self.start, self.start + self.size)


@dataclass(frozen=True)
class StateLayout:
    """State layout: the 15 core states plus optional blocks.

    Parameters
    ----------
    yaw_rate_bias : bool
        Add a heading-rate-input bias state (rad/s).
    yaw_rate_scale : bool
        Add a heading-rate-input scale-factor state (unit 1).
    lag : bool
        Add a fluxgate time-constant state (s).
    eddy : bool
        Add the 9 eddy-current coefficients (s; the measurement model adds ``E·ḣ_E``, with
        ``ḣ_E`` the body-frame rate of change of the Earth field — the lag term's regressor).
    attitude_error : bool
        Add the pitch and roll errors of the attitude reference (rad; the measurement model
        sees ``pitch + δϑ``, ``roll + δγ``).
    """

    yaw_rate_bias: bool = False
    lag: bool = False
    yaw_rate_scale: bool = False
    attitude_error: bool = False
    eddy: bool = False

    @property
    def blocks(self) -> tuple[Block, ...]:
        out = [
            Block("heading_mag", HEADING, ("heading_mag",), ("rad",)),
            Block("inclination", INCLINATION, ("inclination",), ("rad",)),
            Block("field", FIELD, ("field",), ("nT",)),
            Block("induced", INDUCED.start, CORE_LABELS[INDUCED], ("1",) * 9),
            Block("permanent", PERMANENT.start, ("P", "Q", "R"), ("nT",) * 3),
        ]
        pos = N_CORE
        if self.yaw_rate_bias:
            out.append(Block("yaw_rate_bias", pos, ("yaw_rate_bias",), ("rad/s",)))
            pos += 1
        if self.yaw_rate_scale:
            out.append(Block("yaw_rate_scale", pos, ("yaw_rate_scale",), ("1",)))
            pos += 1
        if self.lag:
            out.append(Block("lag", pos, ("lag",), ("s",)))
            pos += 1
        if self.eddy:
            out.append(Block("eddy", pos, EDDY_LABELS, ("s",) * 9))
            pos += 9
        if self.attitude_error:
            out.append(Block("attitude_error", pos, ("pitch_error", "roll_error"),
                             ("rad", "rad")))
            pos += 2
        return tuple(out)

    @property
    def size(self) -> int:
        return sum(b.size for b in self.blocks)

    @property
    def labels(self) -> tuple[str, ...]:
        return tuple(lbl for b in self.blocks for lbl in b.labels)

    @property
    def units(self) -> tuple[str, ...]:
        return tuple(u for b in self.blocks for u in b.units)

    def block(self, name: str) -> Block:
        for b in self.blocks:
            if b.name == name:
                return b
        raise KeyError(f"state layout has no block '{name}' (has {[b.name for b in self.blocks]})")

    def index(self, label: str) -> int:
        try:
            return self.labels.index(label)
        except ValueError:
            raise KeyError(f"state layout has no state '{label}'") from None

    @property
    def bias_index(self) -> int:
        """Index of the yaw-rate bias state, or -1 when absent (for the compiled kernels)."""
        return self.index("yaw_rate_bias") if self.yaw_rate_bias else -1

    @property
    def scale_index(self) -> int:
        """Index of the yaw-rate scale-factor state, or -1 when absent."""
        return self.index("yaw_rate_scale") if self.yaw_rate_scale else -1

    @property
    def lag_index(self) -> int:
        """Index of the lag state, or -1 when absent."""
        return self.index("lag") if self.lag else -1

    @property
    def eddy_index(self) -> int:
        """Index of ``E_xx`` (the other eight follow it, row-major), or -1 when absent."""
        return self.index("E_xx") if self.eddy else -1

    @property
    def attitude_error_index(self) -> int:
        """Index of the pitch-error state (the roll error follows it), or -1 when absent."""
        return self.index("pitch_error") if self.attitude_error else -1

    def zeros(self) -> np.ndarray:
        return np.zeros(self.size)
