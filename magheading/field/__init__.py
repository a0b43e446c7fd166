"""Geomagnetic field models: main field, (crustal anomalies), temporal variations."""

# ruff: noqa: F401  (re-exports; keep this a plain list of imports)

from magheading.field.main import (
    FieldModel,
    FieldModelError,
    MainField,
    decimal_year,
    declination_sigma_deg,
    main_field,
    model_validity,
    wmm_declination_sigma_deg,
)
from magheading.field.temporal import (
    DifiModel,
    TemporalVariationConfig,
    TemporalVariationError,
    sq_variation_ned,
    temporal_variation_ned,
)
