"""The estimate table: one row per input sample, in input order (the output contract).

Columns: ``time_s``, ``heading_mag_deg``, ``heading_mag_sigma_deg``, ``heading_deg`` (true =
magnetic + declination), ``declination_deg``, (when the field prior has a declination
uncertainty) ``declination_sigma_deg`` and ``heading_sigma_deg`` (σ of the true heading,
``√(σ_ψm² + σ_D²)``: the magnetic heading's σ and the declination's, from the field model or
the anomaly map), ``inclination_deg``, ``inclination_sigma_deg``,
``field_nT``, ``field_sigma_nT``, ``a`` … ``k``, ``P_nT``, ``Q_nT``, ``R_nT``, each coefficient
with a ``_sigma`` column, ``nis``, ``gated``, ``warmup`` (inside the start window), and with the
optional states ``yaw_rate_bias_dps``, ``yaw_rate_scale`` (unit 1), ``lag_s``,
``E_xx_s`` … ``E_zz_s`` (the eddy-current matrix, row-major), ``pitch_error_deg`` and ``roll_error_deg`` (the attitude reference's slowly varying errors:
reference = truth − error) (+ sigmas) and ``ins_heading_corrected_deg`` (the INS heading
corrected by the filter).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd

from ..frames import wrap_angle, wrap_deg_360
from ..record import COEFF_NAMES
from .inputs import FilterInputs
from .layout import EDDY_LABELS, FIELD, HEADING, INCLINATION, INDUCED, PERMANENT, StateLayout

__all__ = ["COEFF_COLUMNS", "ATTITUDE_ERROR_COLUMNS", "EDDY_COLUMNS", "OUTPUT_COLUMNS",
           "optional_state_columns", "estimate_frame"]

COEFF_COLUMNS = (*COEFF_NAMES, "P_nT", "Q_nT", "R_nT")
#: Columns of the two attitude-error states, in state order (each with a ``_sigma`` column).
ATTITUDE_ERROR_COLUMNS = ("pitch_error_deg", "roll_error_deg")
#: Columns of the eddy-current block, s, in state order (each with a ``_sigma`` column).
EDDY_COLUMNS = tuple(f"{lbl}_s" for lbl in EDDY_LABELS)
OUTPUT_COLUMNS: tuple[str, ...] = (
    "time_s",
    "heading_mag_deg",
    "heading_mag_sigma_deg",
    "heading_deg",
    "declination_deg",
    "inclination_deg",
    "inclination_sigma_deg",
    "field_nT",
    "field_sigma_nT",
    *COEFF_COLUMNS,
    *(f"{c}_sigma" for c in COEFF_COLUMNS),
    "nis",
    "gated",
)



def optional_state_columns(layout: StateLayout) -> tuple[tuple[str, int, bool], ...]:
    """The columns of the optional states, in table order: ``(name, state index, in
    degrees)``; each has a ``name_sigma`` column after it.  The estimate table and the live
    log both write them from this list."""
    cols: list[tuple[str, int, bool]] = []
    if layout.yaw_rate_bias:
        cols.append(("yaw_rate_bias_dps", layout.bias_index, True))
    if layout.yaw_rate_scale:
        cols.append(("yaw_rate_scale", layout.scale_index, False))
    if layout.lag:
        cols.append(("lag_s", layout.lag_index, False))
    if layout.eddy:
        cols += [(name, layout.eddy_index + m, False) for m, name in enumerate(EDDY_COLUMNS)]
    if layout.attitude_error:
        cols += [(name, layout.attitude_error_index + m, True)
                 for m, name in enumerate(ATTITUDE_ERROR_COLUMNS)]
    return tuple(cols)


def estimate_frame(
    inputs: FilterInputs, layout: StateLayout, x: np.ndarray, sigma: np.ndarray,
    nis: np.ndarray, gated: np.ndarray, warmup: np.ndarray,
) -> pd.DataFrame:
    """Build the output table from state estimates ``x`` and σ, both (N, n)."""
    dec = inputs.prior.declination_rad
    cols: dict[str, Any] = {"time_s": inputs.time_s}
    psi = x[:, HEADING]
    cols["heading_mag_deg"] = wrap_deg_360(np.degrees(psi))
    cols["heading_mag_sigma_deg"] = np.degrees(sigma[:, HEADING])
    cols["heading_deg"] = wrap_deg_360(np.degrees(psi + dec))
    cols["declination_deg"] = np.degrees(dec)
    dec_sig = inputs.prior.declination_sigma_rad
    if dec_sig is not None:
        cols["declination_sigma_deg"] = np.degrees(dec_sig)
        cols["heading_sigma_deg"] = np.degrees(np.hypot(sigma[:, HEADING], dec_sig))
    cols["inclination_deg"] = np.degrees(x[:, INCLINATION])
    cols["inclination_sigma_deg"] = np.degrees(sigma[:, INCLINATION])
    cols["field_nT"] = x[:, FIELD]
    cols["field_sigma_nT"] = sigma[:, FIELD]
    coef = np.column_stack([x[:, INDUCED], x[:, PERMANENT]])
    coef_s = np.column_stack([sigma[:, INDUCED], sigma[:, PERMANENT]])
    for i, c in enumerate(COEFF_COLUMNS):
        cols[c] = coef[:, i]
    for i, c in enumerate(COEFF_COLUMNS):
        cols[f"{c}_sigma"] = coef_s[:, i]
    cols["nis"] = nis
    cols["gated"] = gated.astype(bool)
    cols["warmup"] = warmup.astype(bool)
    for name, j, deg in optional_state_columns(layout):
        cols[name] = np.degrees(x[:, j]) if deg else x[:, j]
        cols[f"{name}_sigma"] = np.degrees(sigma[:, j]) if deg else sigma[:, j]
    if inputs.ins_yaw_rad is not None:
        # the INS heading error is ins_yaw − true heading; the corrected INS heading removes it
        cols["ins_heading_corrected_deg"] = cols["heading_deg"].copy()
        cols["ins_heading_error_deg"] = np.degrees(wrap_angle(inputs.ins_yaw_rad - (psi + dec)))
    return pd.DataFrame(cols)
