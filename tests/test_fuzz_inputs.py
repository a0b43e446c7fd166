"""Property tests: readers, frame validation and the scenario parser fail only with documented
errors (ValueError subclasses with a message), never with anything else."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from magheading.io import read_log
from magheading.record import REQUIRED_COLUMNS, RecordError, validate_frame
from magheading.scenario import ScenarioError, scenario_from_dict

SETTINGS = settings(max_examples=40, deadline=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture])


@SETTINGS
@given(data=st.binary(max_size=2000),
       suffix=st.sampled_from([".csv", ".parquet", ".bin", ".ulg", ".h5"]))
def test_readers_on_random_bytes(tmp_path, data, suffix):
    path = tmp_path / f"log{suffix}"
    path.write_bytes(data)
    try:
        read_log(path)
    except ValueError as exc:  # RecordError and other documented ValueErrors
        assert str(exc)


@SETTINGS
@given(cut=st.floats(0.0, 1.0))
def test_csv_reader_on_truncated_canonical_file(tmp_path, cut):
    n = 50
    t = np.arange(n) * 0.1
    df = pd.DataFrame({"time_s": t, "mag_x_nT": 18000.0 + t, "mag_y_nT": 100.0 * np.sin(t),
                       "mag_z_nT": 50000.0, "pitch_deg": 1.0, "roll_deg": 2.0,
                       "yaw_rate_dps": 0.5})
    text = df.to_csv(index=False)
    path = tmp_path / "log.csv"
    path.write_text(text[: int(cut * len(text))])
    try:
        rec = read_log(path)
    except ValueError as exc:
        assert str(exc)
    else:
        assert len(rec) >= 2


_cells = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**6, 10**6),
                   st.text(max_size=3), st.none())


@SETTINGS
@given(cols=st.lists(st.sampled_from([*REQUIRED_COLUMNS, "yaw_rate_dps", "ins_yaw_deg", "junk"]),
                     min_size=0, max_size=9, unique=True),
       rows=st.integers(0, 6), data=st.data())
def test_validate_frame_never_crashes(cols, rows, data):
    df = pd.DataFrame({c: [data.draw(_cells) for _ in range(rows)] for c in cols})
    rep = validate_frame(df, "fuzz")
    assert all(isinstance(e, str) and e for e in rep.errors)
    if not set(REQUIRED_COLUMNS) <= set(cols):
        assert not rep.ok


_values = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(-10**4, 10**4), st.floats(-1e6, 1e6),
              st.text(max_size=8)),
    lambda inner: st.one_of(st.lists(inner, max_size=4),
                            st.dictionaries(st.text(max_size=8), inner, max_size=4)),
    max_leaves=12,
)
_sections = st.sampled_from(["scenario", "plan", "anomaly", "carrier", "fluxgate", "ins",
                             "temporal", "bogus"])


@SETTINGS
@given(d=st.dictionaries(_sections, st.one_of(_values, st.dictionaries(
    st.sampled_from(["name", "seed", "rate_hz", "segments", "A", "p_nT", "kind", "type",
                     "duration_s", "start_lat_deg", "x"]), _values, max_size=5)), max_size=6))
def test_scenario_parser_raises_only_scenario_errors(d):
    try:
        scenario_from_dict(d)
    except ScenarioError as exc:
        assert str(exc)


def test_missing_columns_are_named():
    rep = validate_frame(pd.DataFrame({"time_s": [0.0, 1.0]}), "x")
    assert not rep.ok and any("mag_x_nT" in e for e in rep.errors)
    with pytest.raises(RecordError, match="no such file"):
        read_log("/nonexistent/log.csv")
