"""Error budget (issue 12: a simulator that does not flatter — what each realism term costs)."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from magheading.analysis.budget import Term, error_budget, without_term
from magheading.cli import app
from magheading.scenario import load_scenario
from magheading.sensors import FLUXGATE_PRESETS


def test_each_term_removes_exactly_its_part_of_the_scenario():
    scn = load_scenario("seed-paper")
    spec = scn.spec
    assert spec.carrier.interference and spec.carrier.currents and spec.carrier.eddy
    assert without_term(scn, Term.SWITCHED_LOADS).spec.carrier.interference == []
    assert without_term(scn, Term.MANOEUVRE_CURRENTS).spec.carrier.currents == []
    assert without_term(scn, Term.EDDY).spec.carrier.eddy is None
    no_lag = without_term(scn, Term.LAG_DELAY)
    assert no_lag.fluxgate.lag_tau_s == 0.0 and no_lag.fluxgate.delay_s == 0.0
    assert no_lag.fluxgate.delay_jitter_s == 0.0
    # everything else kept
    assert no_lag.spec.carrier == spec.carrier
    assert no_lag.fluxgate.flicker_sigma_nT == FLUXGATE_PRESETS["aircraft"]["flicker_sigma_nT"]
    no_temp = without_term(scn, Term.TEMPERATURE).fluxgate
    assert tuple(no_temp.temp_bias_nT_per_K) == (0.0, 0.0, 0.0)
    assert no_temp.lag_tau_s == scn.fluxgate.lag_tau_s
    assert without_term(scn, Term.FLICKER).fluxgate.flicker_sigma_nT == 0.0
    ideal_ins = without_term(scn, Term.INS).ins
    assert ideal_ins.gyro_arw_deg_rth == 0.0 and ideal_ins.attitude_gm_sigma_deg == 0.0
    # the white attitude noise stays the scenario's (the ideal preset's own is larger)
    assert ideal_ins.attitude_noise_deg == scn.ins.attitude_noise_deg
    assert without_term(scn, Term.EDDY).spec.carrier.interference == spec.carrier.interference


@pytest.fixture(scope="module")
def budget():
    # 2 runs × 8 min: the manoeuvres and the first cruise minutes
    return error_budget("seed-paper", 2, (Term.LAG_DELAY, Term.INS), minutes=8.0)


def test_budget_rows_and_shares(budget):
    full, lag, ins = budget
    assert full.removed is None and full.share_deg is None
    assert [r.removed for r in budget[1:]] == [Term.LAG_DELAY, Term.INS]
    for r in budget:
        assert r.runs == 2 and r.rmse_deg > 0 and r.mean_sigma_deg > 0 and r.mean_nees > 0
        assert 0.0 <= r.inside_2sigma <= 1.0
    for r in (lag, ins):
        assert r.share_deg == pytest.approx(max(0.0, full.rmse_deg**2 - r.rmse_deg**2) ** 0.5)


def test_budget_rejects_bad_arguments():
    with pytest.raises(ValueError, match="runs"):
        error_budget("seed-paper", 0)
    with pytest.raises(ValueError, match="after_s"):
        error_budget("seed-paper", 1, (), minutes=4.0, after_s=300.0)


def test_budget_cli_names_unknown_terms():
    res = CliRunner().invoke(app, ["budget", "seed-paper", "--terms", "eddy,wind"])
    assert res.exit_code != 0
    assert "wind" in res.output and "switched-loads" in res.output


def test_filter_options_set_the_config_and_name_bad_ones():
    from magheading.cli_support import filter_config_from_options

    assert filter_config_from_options(None) is None
    cfg = filter_config_from_options(["lag_response_share=0.75", "lag_rate_delay_samples=0",
                                      "adaptive_noise=false"])
    assert cfg.lag_response_share == 0.75 and cfg.lag_rate_delay_samples == 0
    assert cfg.adaptive_noise is False
    with pytest.raises(ValueError, match="KEY=VALUE"):
        filter_config_from_options(["lag_response_share"])
    with pytest.raises(ValueError, match="'no_such_field' is not a FilterConfig field"):
        filter_config_from_options(["no_such_field=1"])
    with pytest.raises(ValueError, match="kind"):
        filter_config_from_options(["kind=ekf"])
    with pytest.raises(ValueError, match="lag_response_share"):
        filter_config_from_options(["lag_response_share=2"])


def test_budget_cli_passes_filter_options(tmp_path):
    args = ["budget", "seed-paper", "--runs", "1", "--minutes", "6", "--terms", "lag-delay",
            "--quiet"]
    plain = CliRunner().invoke(app, args)
    other = CliRunner().invoke(app, [*args, "--filter-option", "lag_response_share=0",
                                     "--filter-option", "lag_rate_delay_samples=1"])
    assert plain.exit_code == 0 and other.exit_code == 0, other.output
    assert "--filter-option lag_response_share=0" in other.output  # the command in the table
    assert plain.output.splitlines()[4] != other.output.splitlines()[4]  # another filter
    bad = CliRunner().invoke(app, [*args, "--filter-option", "nope=1"])
    assert bad.exit_code != 0 and "nope" in bad.output
