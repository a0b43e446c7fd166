"""Tests of magheading.trajectory against closed-form kinematics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from magheading.frames import wrap_angle
from magheading.trajectory import (
    G0_MPS2,
    Climb,
    CompensationBox,
    FlightPlan,
    Manoeuvre,
    Orbit360,
    PitchManoeuvre,
    RollManoeuvre,
    Straight,
    STurns,
    Trajectory,
    TrajectoryError,
    Turn,
    YawManoeuvre,
    flight_plan_from_dict,
    generate_trajectory,
    plan_duration_s,
    segment_from_dict,
)


def _gen(segments, rate=10.0, **kw) -> Trajectory:
    return generate_trajectory(FlightPlan(tuple(segments), **kw), rate)


def _unwrapped(tr: Trajectory) -> np.ndarray:
    return np.unwrap(tr.heading_rad)


def test_shapes_and_time_grid():
    tr = _gen([Straight(10.0)], rate=25.0)
    assert len(tr) == 251
    for name in ("lat_deg", "lon_deg", "alt_m", "north_m", "east_m", "heading_rad", "pitch_rad",
                 "roll_rad", "speed_mps", "yaw_rate_rad_s", "segment_index", "manoeuvre"):
        assert getattr(tr, name).shape == (251,), name
    np.testing.assert_allclose(np.diff(tr.time_s), 0.04, rtol=1e-12)
    # straight north at 60 m/s: 600 m north, nothing east, constant altitude
    assert tr.north_m[-1] == pytest.approx(600.0, abs=1e-9)
    assert np.max(np.abs(tr.east_m)) < 1e-9
    np.testing.assert_allclose(tr.alt_m, 1000.0)


def test_coordinated_turn_rate_and_bank():
    bank = 25.0
    v = 60.0
    tr = _gen([Straight(5.0), Turn(180.0, bank_deg=bank), Straight(5.0)], rate=20.0, speed_mps=v)
    # steady part of the turn: roll at the requested bank and rate = g tan(bank)/V
    steady = np.abs(np.degrees(tr.roll_rad) - bank) < 1e-9
    steady_rate = steady & np.r_[False, steady[:-1]]  # both ends of the interval steady
    assert steady_rate.sum() > 100
    expected = G0_MPS2 * math.tan(math.radians(bank)) / v
    np.testing.assert_allclose(tr.yaw_rate_rad_s[steady_rate], expected, rtol=1e-9)
    # everywhere, the mean rate over an interval is bracketed by g tan(roll)/V at its ends
    # (roll is monotone within each ramp, so the turn rate is too)
    r = G0_MPS2 * np.tan(tr.roll_rad) / v
    lo = np.minimum(r[:-1], r[1:]) - 1e-12
    hi = np.maximum(r[:-1], r[1:]) + 1e-12
    inside = (tr.yaw_rate_rad_s[1:] >= lo) & (tr.yaw_rate_rad_s[1:] <= hi)
    # intervals straddling a ramp/hold kink still satisfy it because rate is monotone there
    assert inside.all()
    # heading change achieved exactly
    psi = _unwrapped(tr)
    assert psi[-1] - psi[0] == pytest.approx(math.pi, abs=1e-12)


def test_roll_is_continuous_at_finite_roll_rate():
    rr = 10.0
    rate = 50.0
    tr = _gen([Straight(2.0), STurns(2, bank_deg=30.0), Straight(2.0)], rate=rate,
              roll_rate_dps=rr)
    step = np.abs(np.diff(np.degrees(tr.roll_rad)))
    assert step.max() <= rr / rate * (1 + 1e-9)
    assert np.degrees(np.abs(tr.roll_rad)).max() == pytest.approx(30.0, abs=1e-9)


def test_small_turn_uses_reduced_bank_and_is_exact():
    # at 10 deg/s roll rate a 2 deg turn cannot reach 30 deg of bank
    tr = _gen([Straight(1.0), Turn(-2.0, bank_deg=30.0), Straight(1.0)], rate=100.0)
    psi = _unwrapped(tr)
    assert psi[-1] - psi[0] == pytest.approx(math.radians(-2.0), abs=1e-13)
    assert np.degrees(np.abs(tr.roll_rad)).max() < 30.0
    assert np.all(tr.roll_rad <= 1e-15)  # left turn: negative roll only


def test_rate_identity_exact_and_wrap_across_north():
    # start at 350 deg true, turn right through north, S-turns, orbit the other way
    tr = _gen([Straight(3.0), Turn(40.0), STurns(1), Orbit360(direction=-1), Straight(1.0)],
              rate=10.0, start_heading_deg=350.0)
    dt = np.diff(tr.time_s)
    rebuilt = wrap_angle(tr.heading_rad[:-1] + tr.yaw_rate_rad_s[1:] * dt)
    assert np.max(np.abs(wrap_angle(rebuilt - tr.heading_rad[1:]))) < 1e-14
    assert tr.yaw_rate_rad_s[0] == 0.0
    # heading is wrapped to (-pi, pi] and actually crosses north (no 2 pi jumps in the rate)
    assert np.all(tr.heading_rad > -math.pi) and np.all(tr.heading_rad <= math.pi)
    assert np.any(np.abs(np.diff(tr.heading_rad)) > math.pi)
    assert np.max(np.abs(tr.yaw_rate_rad_s)) < 0.5
    np.testing.assert_allclose(np.degrees(tr.heading_rad[0]), -10.0, atol=1e-12)
    total = np.degrees(_unwrapped(tr)[-1] - _unwrapped(tr)[0])
    assert total == pytest.approx(40.0 - 360.0, abs=1e-10)


def test_orbit_is_a_circle_with_the_turn_radius():
    # with an (almost) instantaneous roll the orbit is a circle of radius V²/(g tan φ)
    v, bank = 50.0, 30.0
    tr = _gen([Orbit360(direction=1, bank_deg=bank)], rate=20.0, speed_mps=v,
              roll_rate_dps=1e7)
    radius = v**2 / (G0_MPS2 * math.tan(math.radians(bank)))
    # right turn from north: the centre is east of the start
    d = np.hypot(tr.north_m, tr.east_m - radius)
    np.testing.assert_allclose(d, radius, rtol=1e-6)
    # the last sample falls just short of the end of the orbit, on the circle behind the start
    duration = plan_duration_s(FlightPlan((Orbit360(1, bank),), speed_mps=v, roll_rate_dps=1e7))
    assert duration == pytest.approx(2 * math.pi * radius / v, rel=1e-6)
    assert 0.0 <= duration - tr.time_s[-1] < 0.05
    short = (duration - tr.time_s[-1]) * v / radius
    psi = _unwrapped(tr)
    assert psi[-1] - psi[0] == pytest.approx(2 * math.pi - short, abs=1e-6)
    assert tr.north_m[-1] == pytest.approx(-radius * math.sin(short), abs=1e-3)
    assert tr.east_m[-1] == pytest.approx(radius * (1 - math.cos(short)), abs=1e-3)


def test_orbit_with_roll_transitions_returns_near_start():
    v, rr, bank = 60.0, 10.0, 30.0
    tr = _gen([Straight(5.0), Orbit360(direction=-1, bank_deg=bank), Straight(0.1)], rate=10.0,
              speed_mps=v, roll_rate_dps=rr)
    psi = _unwrapped(tr)
    assert psi[-1] - psi[0] == pytest.approx(-2 * math.pi, abs=1e-12)
    # the entry/exit spirals shift the end forward by at most the distance flown while rolling
    t_roll = bank / rr
    n0 = 5.0 * v
    offset = math.hypot(tr.north_m[-1] - n0 - 0.1 * v, tr.east_m[-1])
    assert offset < 2 * v * t_roll
    # and the aircraft really went round: it reached 2R east-west of the entry line
    radius = v**2 / (G0_MPS2 * math.tan(math.radians(bank)))
    assert np.min(tr.east_m) < -1.8 * radius


def test_position_simpson_matches_analytic_arc():
    # heading linear in the steady part: displacement over it is a chord of the circle
    v, bank = 60.0, 20.0
    for rate in (10.0, 1.0):
        tr = _gen([Orbit360(bank_deg=bank)], rate=rate, speed_mps=v, roll_rate_dps=1e7)
        radius = v**2 / (G0_MPS2 * math.tan(math.radians(bank)))
        psi = _unwrapped(tr)
        np.testing.assert_allclose(tr.north_m, radius * np.sin(psi), atol=2e-3)
        np.testing.assert_allclose(tr.east_m, radius * (1 - np.cos(psi)), atol=2e-3)


def test_climb_altitude_change_and_pitch_is_flight_path_angle():
    v, vs, dur = 60.0, 5.0, 60.0
    tr = _gen([Straight(2.0), Climb(dur, vs), Straight(2.0)], rate=10.0, speed_mps=v)
    assert tr.alt_m[-1] - tr.alt_m[0] == pytest.approx(vs * dur, abs=1e-6)
    assert np.max(tr.pitch_rad) >= math.asin(vs / v)
    # numerical integral of V sin(pitch) reproduces the analytic altitude
    from scipy.integrate import cumulative_trapezoid

    h = cumulative_trapezoid(v * np.sin(tr.pitch_rad), tr.time_s, initial=0.0)
    np.testing.assert_allclose(tr.alt_m - tr.alt_m[0], h, atol=0.02)
    # pitch continuous at the plan's pitch rate
    assert np.max(np.abs(np.diff(np.degrees(tr.pitch_rad)))) <= 2.0 / 10.0 * (1 + 1e-9)
    # horizontal distance shrinks by cos(pitch)
    assert tr.north_m[-1] < v * tr.time_s[-1]
    # descent
    tr = _gen([Climb(30.0, -4.0)], rate=10.0)
    assert tr.alt_m[-1] - tr.alt_m[0] == pytest.approx(-120.0, abs=1e-6)
    assert np.all(tr.pitch_rad <= 0)


def test_climb_too_steep_is_rejected():
    with pytest.raises(TrajectoryError, match="vertical_speed_mps"):
        generate_trajectory(FlightPlan((Climb(10.0, 30.0),)), 10.0)
    with pytest.raises(TrajectoryError, match="vertical_speed_mps"):
        generate_trajectory(FlightPlan((Climb(100.0, 70.0),)), 10.0)


def test_compensation_box_headings_and_manoeuvres():
    box = CompensationBox(leg_s=60.0, pitch_amplitude_deg=5.0, roll_amplitude_deg=10.0,
                          yaw_amplitude_deg=5.0, period_s=6.0, cycles=3, first_heading_deg=0.0)
    tr = _gen([Straight(5.0), box], rate=20.0, start_heading_deg=30.0)
    in_box = tr.segment_index == 1
    man = tr.manoeuvre
    straight = in_box & (man == Manoeuvre.STRAIGHT)
    hd = np.degrees(tr.heading_rad) % 360.0
    # legs: straight lead-ins on the four cardinal headings, in order N, E, S, W
    legs = np.round(hd[straight] / 90.0) % 4
    np.testing.assert_allclose(hd[straight], (legs * 90.0), atol=1e-9)
    order = legs[np.r_[True, np.diff(legs) != 0]]
    np.testing.assert_array_equal(order, [0, 1, 2, 3])
    # the first turn (30 -> 0) is the shortest way, i.e. left
    first_turn = in_box & (man == Manoeuvre.TURN) & (tr.time_s < 15.0)
    assert np.all(tr.roll_rad[first_turn] <= 1e-15) and first_turn.any()
    for code, amp in ((Manoeuvre.PITCH, 5.0), (Manoeuvre.ROLL, 10.0)):
        sel = in_box & (man == code)
        # 4 legs × 3 cycles × 6 s at 20 Hz
        assert sel.sum() == pytest.approx(4 * 18.0 * 20, abs=8)
        angle = tr.pitch_rad if code == Manoeuvre.PITCH else tr.roll_rad
        assert np.degrees(angle[sel]).max() == pytest.approx(amp, abs=0.01)
        assert np.degrees(angle[sel]).min() == pytest.approx(-amp, abs=0.01)
    yaw = in_box & (man == Manoeuvre.YAW)
    dev = np.degrees(wrap_angle(tr.heading_rad[yaw] - np.round(tr.heading_rad[yaw] / (np.pi / 2))
                                * (np.pi / 2)))
    assert dev.max() == pytest.approx(5.0, abs=0.01) and dev.min() == pytest.approx(-5.0, abs=0.01)
    np.testing.assert_allclose(tr.roll_rad[yaw], 0.0)
    # pitch manoeuvres do not change the altitude after full cycles; box flown level overall
    assert tr.alt_m[-1] == pytest.approx(1000.0, abs=1e-6)
    rebuilt = wrap_angle(tr.heading_rad[:-1] + tr.yaw_rate_rad_s[1:] * np.diff(tr.time_s))
    assert np.max(np.abs(wrap_angle(rebuilt - tr.heading_rad[1:]))) < 1e-14


def test_single_manoeuvres_return_to_leg_values():
    tr = _gen([PitchManoeuvre(4.0, period_s=5.0, cycles=2), RollManoeuvre(15.0, period_s=4.0),
               YawManoeuvre(3.0, period_s=2.0, cycles=1)], rate=50.0, start_heading_deg=90.0)
    assert tr.time_s[-1] == pytest.approx(10.0 + 12.0 + 2.0)
    assert tr.pitch_rad[-1] == pytest.approx(0.0, abs=1e-12)
    assert tr.roll_rad[-1] == pytest.approx(0.0, abs=1e-12)
    assert tr.heading_rad[-1] == pytest.approx(math.pi / 2, abs=1e-12)
    assert tr.alt_m[-1] == pytest.approx(1000.0, abs=1e-9)
    roll_sel = tr.segment_index == 1
    # coordinated roll: heading swings right by up to 2 g tanA / (V w)
    w = 2 * math.pi / 4.0
    swing = 2 * G0_MPS2 * math.tan(math.radians(15.0)) / (60.0 * w)
    dev = tr.heading_rad[roll_sel] - math.pi / 2
    assert dev.max() == pytest.approx(swing, rel=1e-3)
    assert dev.min() >= -1e-12


def test_segment_index_and_duration():
    plan = FlightPlan((Straight(10.0), Turn(90.0), Straight(10.0)))
    dur = plan_duration_s(plan)
    tr = generate_trajectory(plan, 10.0)
    assert tr.time_s[-1] <= dur < tr.time_s[-1] + 0.1
    assert set(np.unique(tr.segment_index)) == {0, 1, 2}
    assert np.all(np.diff(tr.segment_index) >= 0)
    assert np.all(tr.segment_index[tr.time_s < 10.0 - 1e-9] == 0)
    # turn duration: 2 ramps + steady part, from the closed form
    v, rho, phi = 60.0, math.radians(10.0), math.radians(25.0)
    per_ramp = G0_MPS2 / (v * rho) * -math.log(math.cos(phi))
    hold = (math.pi / 2 - 2 * per_ramp) * v / (G0_MPS2 * math.tan(phi))
    assert dur == pytest.approx(20.0 + 2 * phi / rho + hold, rel=1e-12)


def test_lat_lon_flat_earth():
    tr = _gen([Straight(100.0)], start_heading_deg=45.0, start_lat_deg=60.0)
    # 6 km at 45 deg: lat/lon offsets consistent with local radii within 0.1 %
    dlat_m = np.radians(tr.lat_deg[-1] - 60.0) * 6.39e6
    dlon_m = np.radians(tr.lon_deg[-1] - 30.0) * 6.39e6 * math.cos(math.radians(60.0))
    assert dlat_m == pytest.approx(6000 / math.sqrt(2), rel=5e-3)
    assert dlon_m == pytest.approx(6000 / math.sqrt(2), rel=5e-3)


def test_segment_from_dict_round_trip_and_errors():
    assert segment_from_dict({"type": "turn", "heading_change_deg": -90}) == Turn(-90.0)
    assert segment_from_dict({"type": "s_turns", "count": 3}) == STurns(3)
    assert segment_from_dict({"type": "compensation_box", "leg_s": 90}) == CompensationBox(90)
    with pytest.raises(TrajectoryError, match="unknown type 'loop'"):
        segment_from_dict({"type": "loop"})
    with pytest.raises(TrajectoryError, match="'type'"):
        segment_from_dict({"duration_s": 3})
    with pytest.raises(TrajectoryError, match="'duraton_s'"):
        segment_from_dict({"type": "straight", "duraton_s": 3})
    with pytest.raises(TrajectoryError, match="missing key.*'duration_s'"):
        segment_from_dict({"type": "straight"})
    with pytest.raises(TrajectoryError, match="bank_deg"):
        segment_from_dict({"type": "orbit360", "bank_deg": 95})
    plan = flight_plan_from_dict({"speed_mps": 40, "segments": [
        {"type": "straight", "duration_s": 5}, {"type": "orbit360", "direction": -1}]})
    assert plan.speed_mps == 40 and plan.segments[1] == Orbit360(-1)
    with pytest.raises(TrajectoryError, match=r"segments\[1\]"):
        flight_plan_from_dict({"segments": [{"type": "straight", "duration_s": 5}, {"type": "x"}]})
    with pytest.raises(TrajectoryError, match="'speed'"):
        flight_plan_from_dict({"speed": 3, "segments": [{"type": "straight", "duration_s": 5}]})


@pytest.mark.parametrize(
    "factory, match",
    [
        (lambda: Straight(-1.0), "Straight.duration_s"),
        (lambda: Straight(float("nan")), "Straight.duration_s"),
        (lambda: Turn(0.0), "heading_change_deg"),
        (lambda: Turn(90.0, bank_deg=0.0), "Turn.bank_deg"),
        (lambda: Orbit360(direction=2), "Orbit360.direction"),
        (lambda: STurns(0), "STurns.count"),
        (lambda: STurns(2.5), "STurns.count"),
        (lambda: CompensationBox(leg_s=30.0), "CompensationBox.leg_s"),
        (lambda: CompensationBox(roll_amplitude_deg=-1.0), "roll_amplitude_deg"),
        (lambda: Climb(10.0, 0.0), "vertical_speed_mps"),
        (lambda: PitchManoeuvre(0.0), "PitchManoeuvre.amplitude_deg"),
        (lambda: FlightPlan(()), "segments"),
        (lambda: FlightPlan((Straight(1.0),), speed_mps=0.0), "speed_mps"),
        (lambda: FlightPlan((Straight(1.0),), start_lat_deg=90.0), "start_lat_deg"),
        (lambda: FlightPlan(("straight",)), r"segments\[0\]"),
    ],
)
def test_bad_parameters_raise_named_errors(factory, match):
    with pytest.raises(TrajectoryError, match=match):
        factory()
    assert issubclass(TrajectoryError, ValueError)


def test_bad_rate():
    plan = FlightPlan((Straight(1.0),))
    with pytest.raises(TrajectoryError, match="rate_hz"):
        generate_trajectory(plan, 0.0)
    with pytest.raises(TrajectoryError, match="rate_hz"):
        generate_trajectory(FlightPlan((Straight(0.05),)), 10.0)
