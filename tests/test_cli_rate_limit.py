"""``estimate --max-update-rate-hz``: the update-rate limit from the command line."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from magheading.cli import app
from magheading.io.generic import read_frame
from magheading.scenario import _bundled_dir

runner = CliRunner()


@pytest.fixture(scope="module")
def fast_flight(tmp_path_factory):
    d = tmp_path_factory.mktemp("fast")
    text = (_bundled_dir() / "textbook.toml").read_text(encoding="utf-8")
    assert "rate_hz = 10.0" in text
    scn = d / "fast.toml"
    scn.write_text(text.replace("rate_hz = 10.0", "rate_hz = 100.0"), encoding="utf-8")
    res = runner.invoke(app, ["simulate", str(scn), "--minutes", "0.5", "-o", str(d / "f.csv")])
    assert res.exit_code == 0, res.output
    return d / "f.csv"


@pytest.mark.parametrize(("limit", "expected_hz"), [(None, 100.0 / 4), ("50", 50.0), ("0", None)])
def test_limit_sets_the_update_rate(tmp_path, fast_flight, limit, expected_hz) -> None:
    out = tmp_path / "e.csv"
    args = ["estimate", str(fast_flight), "-o", str(out), "--quiet"]
    if limit is not None:
        args += ["--max-update-rate-hz", limit]
    res = runner.invoke(app, args)
    assert res.exit_code in (0, 3), res.output
    df, meta = read_frame(out)
    assert len(df) == 3001  # every input row estimated
    if expected_hz is None:  # off: every sample updates, no limit reported
        assert "update_rate_hz" not in meta["summary"]
    else:
        assert meta["summary"]["update_rate_hz"] == pytest.approx(expected_hz, rel=1e-6)


def test_negative_limit_is_refused(tmp_path, fast_flight) -> None:
    res = runner.invoke(app, ["estimate", str(fast_flight), "-o", str(tmp_path / "e.csv"),
                              "--max-update-rate-hz", "-5"])
    assert res.exit_code != 0
    assert "--max-update-rate-hz" in res.output
