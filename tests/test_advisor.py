"""Manoeuvre advisor: bounds per candidate, observability names, recommendation, plan checks."""

from __future__ import annotations

import json

import numpy as np
import pytest

from magheading.analysis.advisor import (
    AdvisorConfig,
    AdvisorError,
    StopReason,
    advise,
    list_plans,
    load_plan,
    plan_from_dict,
    recommend,
)

# 2 Hz keeps the four bundled plans to about a second each; the conclusions do not need 10 Hz.
CFG = AdvisorConfig(rate_hz=2.0)
MANOEUVRING = {"turn360", "s-turns", "compensation-box"}


@pytest.fixture(scope="module")
def advice():
    return advise(["turn360", "s-turns", "compensation-box", "level-cruise"], config=CFG)


def _by_name(advice):
    return {c.name: c for c in advice.candidates}


def test_bundled_plans_are_listed():
    names = {n for n, _ in list_plans()}
    assert {"turn360", "s-turns", "compensation-box", "level-cruise"} <= names
    assert all(desc for _, desc in list_plans())


def test_manoeuvres_beat_level_cruise(advice):
    c = _by_name(advice)
    level = c["level-cruise"].best_heading_sigma_deg
    # level flight: the heading offset is absorbed by the rotation part of A, so the bound stays
    # prior-limited (a sizeable fraction of the 20° prior); a turn makes it observable
    assert level > 0.25 * CFG.filter_config.heading_sigma0_deg
    for name in ("turn360", "s-turns"):
        assert c[name].best_heading_sigma_deg < level / 20.0
        # the bound after the manoeuvre segment is already far below the straight lead-in
        seg = c[name].segments
        assert seg[1].heading_sigma_deg < seg[0].heading_sigma_deg / 10.0


def test_level_cruise_names_heading_rotation_combination(advice):
    level = _by_name(advice)["level-cruise"]
    last = level.segments[-1]
    assert any("heading offset" in w and "rotation" in w for w in last.weak_directions)
    # b and d (the rotation about the vertical) and the vertical couplings stay unobservable
    assert {"b", "d", "c", "P"} <= set(last.unobservable)
    for c in MANOEUVRING:
        after = _by_name(advice)[c].segments[-1]
        assert not any("heading offset" in w for w in after.weak_directions)


def test_unobservable_list_matches_ratio(advice):
    for c in advice.candidates:
        for s in c.segments:
            listed = set(s.unobservable)
            for lbl, r in s.coefficient_ratio.items():
                assert (r >= CFG.unobservable_ratio) == (lbl in listed)
                assert 0.0 < r <= 1.0 + 1e-9  # a bound never exceeds a prior without jumps


def test_recommendation_picks_a_manoeuvre(advice):
    rec = advice.recommendation
    assert rec.candidate in MANOEUVRING
    chosen = _by_name(advice)[rec.candidate]
    assert 0.0 <= rec.fly_s <= chosen.duration_s
    if rec.stop is StopReason.TARGET:
        assert rec.heading_sigma_deg <= CFG.target_deg
        # no other candidate reaches the target sooner
        others = [c.target_time_s for c in advice.candidates if c.target_time_s is not None]
        assert rec.fly_s == min(others)
    else:
        assert all(c.target_time_s is None for c in advice.candidates)
    # the chosen flying time lies within (or right after) a manoeuvre, not deep in the cruise
    assert chosen.segments[rec.segment_index].kind != "straight"


def test_target_time_is_first_crossing_and_monotone(advice):
    for c in advice.candidates:
        if c.target_time_s is not None:
            k = int(np.searchsorted(c.time_s, c.target_time_s))
            assert c.heading_sigma_deg[k] <= CFG.target_deg
            assert np.all(c.heading_sigma_deg[:k] > CFG.target_deg)
    # a looser target is reached no later: re-evaluate the recommendation with a loose target
    loose = AdvisorConfig(rate_hz=2.0, target_deg=1.0)
    s_turns = advise(["s-turns"], config=loose).candidates[0]
    strict = _by_name(advice)["s-turns"]
    assert s_turns.target_time_s is not None
    if strict.target_time_s is not None:
        assert s_turns.target_time_s <= strict.target_time_s


def test_plateau_when_target_out_of_reach():
    # 0.001° is beyond any plan here (the attitude noise alone limits the bound far above it)
    cfg = AdvisorConfig(rate_hz=2.0, target_deg=0.001)
    adv = advise(["turn360", "level-cruise"], config=cfg)
    c = _by_name(adv)
    assert all(x.target_time_s is None for x in adv.candidates)
    rec = adv.recommendation
    assert rec.stop is StopReason.PLATEAU and rec.candidate == "turn360"
    assert rec.fly_s == c["turn360"].plateau_time_s < c["turn360"].duration_s
    assert rec.heading_sigma_deg <= c["turn360"].best_heading_sigma_deg * (
        1 + cfg.plateau_tolerance)
    assert recommend(adv.candidates) == rec


def test_json_summary_round_trips(advice):
    d = json.loads(json.dumps(advice.to_dict()))
    assert [c["name"] for c in d["candidates"]] == [c.name for c in advice.candidates]
    assert d["recommendation"]["candidate"] == advice.recommendation.candidate
    assert len(d["candidates"][0]["segments"]) == len(advice.candidates[0].segments)


def _doc(**plan_extra):
    plan = {"segments": [{"type": "straight", "duration_s": 30.0}], **plan_extra}
    return {"plan": plan}


@pytest.mark.parametrize(
    ("doc", "key"),
    [
        ({**_doc(), "anomaly": {"kind": "none"}}, "anomaly"),
        (_doc(start_heading_deg=10.0), "plan.start_heading_deg"),
        ({**_doc(), "candidate": {"title": "x"}}, "candidate.title"),
        ({"plan": {"segments": [{"type": "orbit360", "bank": 30.0}]}}, "bank"),
        ({"plan": {"segments": [{"type": "loop", "duration_s": 3.0}]}}, "loop"),
        ({"candidate": {"name": "x"}}, "plan"),
    ],
)
def test_bad_keys_are_rejected_naming_the_key(doc, key):
    with pytest.raises(AdvisorError, match=key):
        plan_from_dict(doc, source="bad.toml")


def test_plan_file_and_unknown_name(tmp_path):
    p = tmp_path / "mine.toml"
    p.write_text('[plan]\nspeed_mps = 55.0\n[[plan.segments]]\ntype = "orbit360"\n'
                 'bank_deg = 20.0\n[[plan.segments]]\ntype = "straight"\nduration_s = 60.0\n')
    cand = load_plan(p)
    assert cand.name == "mine" and len(cand.plan["segments"]) == 2
    with pytest.raises(AdvisorError, match="unknown plan"):
        load_plan("no-such-plan")
    bad = tmp_path / "bad.toml"
    bad.write_text('[plan]\nsped_mps = 55.0\n[[plan.segments]]\ntype = "straight"\n'
                   'duration_s = 6.0\n')
    with pytest.raises(AdvisorError, match=r"plan\.sped_mps"):
        load_plan(bad)


def test_cli_advise_json_and_bad_plan(tmp_path):
    from typer.testing import CliRunner

    from magheading.cli import app

    runner = CliRunner()
    res = runner.invoke(app, ["advise", "turn360", "level-cruise", "--rate-hz", "1", "--json"])
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    assert d["recommendation"]["candidate"] == "turn360"
    bad = tmp_path / "bad.toml"
    bad.write_text('[plan]\n[[plan.segments]]\ntype = "straight"\nduration_s = 6.0\nfoo = 1\n')
    res = runner.invoke(app, ["advise", str(bad)])
    assert res.exit_code == 2
    assert "foo" in res.output
