"""Geomagnetic field models: main field, (crustal anomalies), temporal variations."""

from magheading.field.main import (
    FieldModel,
    FieldModelError,
    MainField,
    decimal_year,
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
