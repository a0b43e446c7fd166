"""Pictures and progress (issue 13, item 6): progress on stderr off a terminal, ``--quiet``,
``--plot DIR``, Ctrl-C (exit 130, what was saved, the command that resumes), ``evaluate`` on a
short flight (adapted settle time, strict JSON) and ``study payload-release --minutes``."""

from __future__ import annotations

import io
import json
import re
import shlex
import subprocess
import sys
import warnings
from itertools import pairwise
from pathlib import Path

import pytest
from typer.testing import CliRunner

from magheading.cli import app
from magheading.progress import ProgressLine, WorkCounter, reporting
from magheading.record import FlightRecord, read_record, write_record
from magheading.scenario import load_scenario, simulate

runner = CliRunner()
PNG = b"\x89PNG\r\n\x1a\n"
PCT = re.compile(r"(\d+\.\d) % \((\d+)/(\d+)")


def _no_nan(text: str) -> None:
    raise ValueError(f"not strict JSON: {text}")


@pytest.fixture(scope="module")
def flight(tmp_path_factory) -> Path:
    """A 3-minute seed-paper flight (S-turns: the calibration is observable)."""
    d = tmp_path_factory.mktemp("flight")
    return write_record(simulate(load_scenario("seed-paper"), seed=3, minutes=3), d / "f.csv")


@pytest.fixture(scope="module")
def short(flight) -> Path:
    """Its first 100 s (less of the smoother's work)."""
    rec = read_record(flight)
    return write_record(FlightRecord(rec.data[rec.data["time_s"] <= 100.0].reset_index(
        drop=True), rec.meta), flight.with_name("short.csv"))


def _pngs(directory: Path, names: tuple[str, ...]) -> None:
    for name in names:
        p = directory / name
        assert p.is_file(), f"{p} missing (have {sorted(q.name for q in directory.iterdir())})"
        data = p.read_bytes()
        assert data[:8] == PNG and len(data) > 5000, p


# ---------------------------------------------------------------- the renderer
def test_progress_line_off_a_terminal_prints_every_five_percent():
    buf = io.StringIO()
    bar = ProgressLine("job", buf, tty=False, unit="rows", clock=lambda: 0.0)
    for k in range(0, 1001):
        bar(k, 1000)
    bar(1000, 1000)  # a repeated final call prints nothing more
    lines = buf.getvalue().splitlines()
    pcts = [float(PCT.search(line).group(1)) for line in lines]
    assert pcts[0] == 0.0 and pcts[-1] == 100.0
    assert len(lines) == 21 and all(b - a == pytest.approx(5.0) for a, b in pairwise(pcts))
    assert "\r" not in buf.getvalue() and lines[-1].startswith("job: 100.0 % (1000/1000 rows)")


def test_progress_line_in_a_terminal_refreshes_one_line():
    buf = io.StringIO()
    t = iter(range(10**6))
    bar = ProgressLine("job", buf, tty=True, clock=lambda: next(t) * 0.05)
    for k in range(101):
        bar(k, 100)
    out = buf.getvalue()
    assert out.count("\n") == 1 and out.endswith("\n") and out.count("\r") > 10
    assert "100.0 %" in out.rsplit("\r", 1)[-1]


def test_quiet_progress_line_and_reporting_scope():
    buf = io.StringIO()
    bar = ProgressLine("job", buf, quiet=True, tty=False)
    bar.stage("reading")
    bar(5, 10)
    assert buf.getvalue() == ""
    seen: list[tuple[int, int]] = []
    assert not WorkCounter(10).active  # no callback installed: a no-op
    with reporting(lambda d, n: seen.append((d, n))):
        w = WorkCounter(1000)
        for _ in range(1000):
            w.add()
        w.finish()
    assert seen[-1] == (1000, 1000) and 150 <= len(seen) <= 210


# ---------------------------------------------------------------- calibrate (subprocess)
def test_calibrate_progress_off_a_terminal(short, tmp_path):
    exe = [sys.executable, "-c", "from magheading.cli import app; app(prog_name='magheading')"]
    cal = tmp_path / "cal.json"
    run = subprocess.run([*exe, "calibrate", str(short), "--export", "json", "-o", str(cal),
                          "--force"], capture_output=True, text=True, timeout=300)
    assert run.returncode in (0, 3), run.stderr  # 3: forced although not informative enough
    lines = [ln for ln in run.stderr.splitlines() if PCT.search(ln)]
    pcts = [float(PCT.search(ln).group(1)) for ln in lines]
    assert "\r" not in run.stderr  # stderr is a pipe: lines, no refreshing
    assert len(pcts) >= 15 and pcts[-1] == 100.0 and pcts == sorted(pcts)
    assert all(b - a <= 6.0 for a, b in pairwise(pcts))  # a line every ~5 %
    assert str(cal) in run.stdout and json.loads(cal.read_text())["A"]


def test_calibrate_plot_and_quiet_keeps_errors(short, tmp_path):
    plots = tmp_path / "plots"
    quiet = runner.invoke(app, ["calibrate", str(short), "--export", "json", "-o",
                                str(tmp_path / "q.json"), "--quiet", "--plot", str(plots)])
    assert quiet.stdout == "" and "calibrate:" not in quiet.stderr and "%" not in quiet.stderr
    if quiet.exit_code == 0:
        assert quiet.stderr == "" and json.loads((tmp_path / "q.json").read_text())["A"]
    else:  # a refusal is an error: printed all the same (and the figures still drawn)
        assert quiet.exit_code in (3, 4) and "error: calibration refused" in quiet.stderr
    _pngs(plots, ("q_heading.png", "q_residual.png", "q_coefficients.png", "q_deviation.png"))
    bad = runner.invoke(app, ["calibrate", str(short), "--export", "nope", "-o",
                              str(tmp_path / "x.json"), "--quiet"])
    assert bad.exit_code == 2 and "error: --export 'nope'" in bad.stderr


# ---------------------------------------------------------------- estimate (in process)
def test_estimate_plot_and_progress(flight, tmp_path):
    out, plots = tmp_path / "est.csv", tmp_path / "plots"
    res = runner.invoke(app, ["estimate", str(flight), "-o", str(out), "--plot", str(plots)])
    assert res.exit_code in (0, 3), res.output
    assert "estimate: reading" in res.stderr and "100.0 % (1801/1801 rows)" in res.stderr
    summary = json.loads(res.stdout, parse_constant=_no_nan)
    names = ("est_heading.png", "est_nis.png", "est_coefficients.png", "est_deviation.png")
    assert sorted(Path(p).name for p in summary["plots"]) == sorted(names)
    _pngs(plots, names)


def test_ctrl_c_in_estimate_keeps_the_checkpoint_and_says_how_to_resume(flight, tmp_path,
                                                                      monkeypatch):
    out, ck = tmp_path / "est.csv", tmp_path / "ck"
    real = ProgressLine.__call__

    def interrupted(self, done, total):
        real(self, done, total)
        if done >= 1200:
            raise KeyboardInterrupt

    monkeypatch.setattr(ProgressLine, "__call__", interrupted)
    res = runner.invoke(app, ["estimate", str(flight), "-o", str(out), "--checkpoint", str(ck)])
    assert res.exit_code == 130
    msg = res.stderr.strip().splitlines()[-1]
    assert msg.startswith("interrupted: the checkpoint") and "of 1801 rows" in msg
    assert not out.exists()
    cmd = msg.split("resume with: ", 1)[1]
    argv = shlex.split(cmd)
    assert argv[:2] == ["magheading", "estimate"] and "--checkpoint" in argv
    monkeypatch.setattr(ProgressLine, "__call__", real)
    again = runner.invoke(app, argv[1:])
    assert again.exit_code in (0, 3), again.output
    assert json.loads(again.stdout)["checkpoint"]["resumed_from_row"] >= 1200
    assert out.is_file()


def test_ctrl_c_in_montecarlo_tells_the_kept_runs(tmp_path, monkeypatch):
    from magheading.analysis import montecarlo as mc

    real = mc.run_one

    def second_run_interrupted(spec, index):
        if index == 1:
            raise KeyboardInterrupt
        return real(spec, index)

    monkeypatch.setattr(mc, "run_one", second_run_interrupted)
    out = tmp_path / "mc.nc"
    res = runner.invoke(app, ["montecarlo", "seed-paper", "--runs", "2", "--minutes", "2",
                              "--filter", "ekf", "-o", str(out)])
    assert res.exit_code == 130
    msg = res.stderr.strip().splitlines()[-1]
    assert "interrupted: 1 of 2 runs are kept in" in msg and "mc.nc.parts" in msg
    assert "resume with the same command: magheading montecarlo seed-paper --runs 2" in msg


# ---------------------------------------------------------------- evaluate on short flights
@pytest.mark.parametrize("minutes", [3.0, 1.5])
def test_evaluate_short_flight_adapts_settle_and_gives_strict_json(flight, tmp_path, minutes):
    if minutes < 3.0:  # the first minutes of the same flight
        rec = read_record(flight)
        rec = FlightRecord(rec.data[rec.data["time_s"] <= 60.0 * minutes].reset_index(drop=True),
                           rec.meta)
        flight = write_record(rec, tmp_path / "f.csv")
    est = tmp_path / "e.csv"
    q = runner.invoke(app, ["--quiet", "estimate", str(flight), "-o", str(est)])
    assert q.exit_code in (0, 3) and q.stdout == "" and est.is_file()  # global --quiet
    assert "estimate:" not in q.stderr and " % (" not in q.stderr
    res = runner.invoke(app, ["evaluate", str(est), "--truth", str(flight), "--json",
                              "--no-pcrb"])
    assert res.exit_code == 0, res.output
    ev = json.loads(res.stdout, parse_constant=_no_nan)
    span = 60.0 * minutes
    assert 0.0 < ev["settle_s"] < span and ev["samples"] >= 10
    assert ev["pcrb_heading_rms_deg"] is None and ev["rmse_over_pcrb"] is None
    assert "note: the flight is" in res.stderr and ev["notes"]
    if minutes < 2:  # shorter than the start window: said, not hidden
        assert any("start window" in n for n in ev["notes"])
    bad = runner.invoke(app, ["evaluate", str(est), "--truth", str(flight), "--settle-s",
                              str(span + 10), "--no-pcrb"])
    assert bad.exit_code == 2 and "at least 10 are needed" in bad.stderr


# ---------------------------------------------------------------- study
def test_study_plot_without_trace_leaks_no_warning(tmp_path):
    from magheading.analysis.release_study import plot_study

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        p = plot_study({"trace": {}, "t_change_s": None}, tmp_path / "s.png")
    assert p.read_bytes()[:8] == PNG


def test_study_short_flight_has_numbers(tmp_path):
    from importlib import resources

    text = (resources.files("magheading") / "scenarios" / "payload-release.toml").read_text()
    toml = tmp_path / "release-4hz.toml"  # --scenario takes a file; 4 Hz: less work
    toml.write_text(text.replace("rate_hz = 10.0", "rate_hz = 4.0"))
    res = runner.invoke(app, ["study", "payload-release", "--scenario", str(toml), "--runs", "1",
                              "--minutes", "3.5", "-o", str(tmp_path / "rs")])
    assert res.exit_code == 0, res.output
    assert "moved to 150 s" in res.stderr and "100.0 %" in res.stderr
    rows = {ln.split("|")[1].strip(): [c.strip() for c in ln.split("|")[2:5]]
            for ln in res.stdout.splitlines() if ln.startswith("| ") and "method" not in ln}
    assert set(rows) == {"none", "known-time", "switching", "ekf-cusum", "glr", "pcrb"}
    for name, cells in rows.items():  # before, 0–60 s, 60–300 s: numbers for every method
        assert all(re.fullmatch(r"\d+\.\d{4}", c) for c in cells), (name, cells)
    study = json.loads((tmp_path / "rs" / "release_study.json").read_text())
    assert study["config"]["event_time_s"] == 150.0 and study["trace"]
    assert (tmp_path / "rs" / "release_study.png").read_bytes()[:8] == PNG
    bad = runner.invoke(app, ["study", "payload-release", "--scenario", "seed-paper",
                              "--minutes", "4"])
    assert bad.exit_code == 2 and "no carrier change event" in bad.stderr
