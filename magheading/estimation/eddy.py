"""Do the data support the eddy-current block?  (``FilterConfig.eddy_currents``.)

The 9 eddy states (the Tolles–Lawson matrix ``E`` of a field ``E·ḣ_E``, see
:func:`~.models.measurement_model`) help where the carrier's conducting structure makes such a
field, and cost variance where it does not.  :func:`eddy_evidence` runs the filter with the
block over the start window and tests ``E = 0`` at the window's end with the Wald statistic
``Êᵀ P_E⁻¹ Ê`` against its χ²(9) quantile (``E`` with the lag state free: the test asks for
more than a common time constant).  Causal and cheap: one run of the start window.

Measured 2026-12-21 (4-min flights, seeds 0–2): the textbook flight with a strong eddy matrix
(``tests/test_eddy.py``, entries of 0.005–0.04 s) 907, 1301, 1740; the ideal textbook flight
2.3, 4.7, 3.5; ``seed-paper`` (eddy entries up to 0.0025 s) 17.8, 12.9, 13.2 — against the
99 % quantile 21.7.  A prequential log-likelihood comparison of the two filters over the same
rows was tried and dropped: the refits' early rows, whose innovations are thousands of nT
while the coefficients are unknown, set its sign (−5000…+6000 on the same flights).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.stats import chi2

from .config import FilterConfig
from .engine import Engine
from .inputs import FilterInputs
from .start import start_window_end

__all__ = ["EddyEvidence", "eddy_evidence"]


@dataclass(frozen=True)
class EddyEvidence:
    """What the start window says about the eddy-current block.

    Attributes
    ----------
    wald : float
        ``Êᵀ P_E⁻¹ Ê`` at the window's end (χ²(9) when there is no eddy field).
    wald_threshold : float
        The χ²(9) quantile it is compared with.
    window_s : float
        The window, s.
    eddy_s : ndarray (3, 3)
        ``Ê`` at the window's end, s (row-major as the states).
    eddy_sigma_s : ndarray (3, 3)
        Its σ, s.
    """

    wald: float
    wald_threshold: float
    window_s: float
    eddy_s: np.ndarray
    eddy_sigma_s: np.ndarray

    @property
    def supported(self) -> bool:
        """The window rejects ``E = 0``."""
        return bool(self.wald > self.wald_threshold)

    def as_dict(self) -> dict[str, object]:
        return {"wald": self.wald, "wald_threshold": self.wald_threshold,
                "window_s": self.window_s, "supported": self.supported,
                "eddy_s": self.eddy_s.tolist(), "eddy_sigma_s": self.eddy_sigma_s.tolist()}


def eddy_evidence(inputs: FilterInputs, config: FilterConfig | None = None,
                  window_s: float | None = None, alpha: float = 0.01) -> EddyEvidence:
    """Test the eddy block on the start window.

    Parameters
    ----------
    inputs : FilterInputs
    config : FilterConfig, optional
        The tuning (run with ``eddy_currents=True``; it needs the lag state).
    window_s : float, optional
        Span from the first sample, s (default: ``config.start_window_s``).
    alpha : float
        Level of the test (the χ²(9) quantile at ``1 − alpha``).
    """
    cfg = replace(config or FilterConfig(), eddy_currents=True)
    span = float(cfg.start_window_s if window_s is None else window_s)
    if not span > 0:
        raise ValueError(f"eddy_evidence: window_s must be > 0 s, got {span}")
    if not 0 < alpha < 1:
        raise ValueError(f"eddy_evidence: alpha must be in (0, 1), got {alpha}")
    stop = min(start_window_end(inputs.dt_s, span) + 2, len(inputs))
    if stop < 2:
        raise ValueError("eddy_evidence: the log is shorter than two samples")
    eng = Engine(cfg)
    st, _ = eng.run(eng.initial_state(inputs), inputs, 0, stop)
    e = cfg.layout.block("eddy").slice
    E, PE = st.x[e].copy(), 0.5 * (st.P[e, e] + st.P[e, e].T)
    wald = float(E @ np.linalg.solve(PE, E))
    return EddyEvidence(wald, float(chi2.ppf(1.0 - alpha, 9)), span, E.reshape(3, 3),
                        np.sqrt(np.diag(PE)).reshape(3, 3))
