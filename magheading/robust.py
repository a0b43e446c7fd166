"""Former home of the robust estimation pipeline (kept so existing imports work).

The pieces now live where they belong:

* input cleaning — :mod:`magheading.cleaning` (beside the record contract);
* filter health statistics — :mod:`magheading.analysis.health`;
* orchestration (segments, causal restarts, one row per input row) — :mod:`magheading.pipeline`.

:func:`estimate_robust` here keeps the old return shape ``(frame, report)``; new code calls
:func:`magheading.pipeline.estimate_robust`, which also returns the summary and the events.
"""

from __future__ import annotations

from typing import Any

import pandas as pd

from .analysis.health import HealthConfig, covariance_healthy, nis_run_test
from .cleaning import CleanConfig, DataFault, FaultEvent, FaultReport, clean_record
from .pipeline import Restart
from .pipeline import estimate_robust as _pipeline_estimate
from .record import FlightRecord

__all__ = [
    "DataFault",
    "CleanConfig",
    "FaultEvent",
    "FaultReport",
    "clean_record",
    "HealthConfig",
    "Restart",
    "nis_run_test",
    "covariance_healthy",
    "estimate_robust",
]


def estimate_robust(
    record: FlightRecord | pd.DataFrame,
    options: Any = None,
    *,
    clean: CleanConfig | None = None,
    health: HealthConfig | None = None,
) -> tuple[pd.DataFrame, FaultReport]:
    """:func:`magheading.pipeline.estimate_robust`, returning ``(frame, report)``."""
    res = _pipeline_estimate(record, options, clean=clean, health=health)
    return res.frame, res.report
