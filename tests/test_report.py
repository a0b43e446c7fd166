"""CLI `montecarlo` + `report`: the HTML file is self-contained and renders in Chromium."""

from __future__ import annotations

import base64
import io
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from magheading.cli import app

CHROMIUM = Path("/usr/bin/chromium")
FIGURES = ("coefficient_errors", "heading_envelope", "consistency", "trajectory")


@pytest.fixture(scope="module")
def campaign(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("rep") / "res.nc"
    res = CliRunner().invoke(app, ["montecarlo", "seed-paper", "--runs", "2", "--minutes", "3",
                                   "--filter", "ekf", "--seed", "11", "-o", str(out)])
    assert res.exit_code == 0, res.output
    assert "2 runs" in res.output
    return out


@pytest.fixture(scope="module")
def report(campaign) -> Path:
    html = campaign.with_name("report.html")
    res = CliRunner().invoke(app, ["report", str(campaign), "-o", str(html)])
    assert res.exit_code == 0, res.output
    return html


def _images(text: str) -> dict[str, bytes]:
    found = re.findall(r"<img class='figure' id='fig-([a-z_]+)'[^>]*"
                       r"src='data:image/png;base64,([A-Za-z0-9+/=]+)'>", text)
    return {name: base64.b64decode(data) for name, data in found}


def test_report_self_contained_with_every_figure(report):
    text = report.read_text(encoding="utf-8")
    imgs = _images(text)
    assert set(imgs) == set(FIGURES)
    import matplotlib.image as mpimg

    for name, png in imgs.items():
        arr = mpimg.imread(io.BytesIO(png), format="png")
        assert arr.shape[0] > 200 and arr.shape[1] > 200, name
        assert arr[..., :3].std() > 0.01, f"{name} is blank"
    # nothing outside the file
    assert not re.search(r"<(script|link|iframe)\b", text)
    assert not re.search(r"(src|href)\s*=\s*['\"](http|//|file:)", text)
    # tables: every core state, the scenario and versions
    for st in ("heading_mag", "inclination", "field", *"abcdefghk", "P", "Q", "R"):
        assert f"<td class=\"l\">{st}</td>" in text, st
    assert "seed-paper" in text and "numpy" in text and "NIS autocorrelation" in text


def test_report_and_montecarlo_errors(tmp_path):
    r = CliRunner().invoke(app, ["report", str(tmp_path / "missing.nc"), "-o",
                                 str(tmp_path / "x.html")])
    assert r.exit_code != 0 and "not found" in r.output
    r = CliRunner().invoke(app, ["montecarlo", "seed-paper", "--runs", "0", "-o",
                                 str(tmp_path / "x.nc")])
    assert r.exit_code != 0 and "runs" in r.output
    r = CliRunner().invoke(app, ["montecarlo", "no-such-scenario", "--runs", "1", "-o",
                                 str(tmp_path / "x.nc")])
    assert r.exit_code != 0


def test_montecarlo_cli_resumes(campaign):
    """Running the same command again computes nothing new and gives the same numbers."""
    from magheading.analysis import montecarlo as mc

    first = mc.load_results(campaign)
    parts = mc.parts_dir_for(campaign)
    stamps = {p.name: p.stat().st_mtime_ns for p in parts.glob("run_*.nc")}
    res = CliRunner().invoke(app, ["montecarlo", "seed-paper", "--runs", "2", "--minutes", "3",
                                   "--filter", "ekf", "--seed", "11", "-o", str(campaign)])
    assert res.exit_code == 0, res.output
    assert {p.name: p.stat().st_mtime_ns for p in parts.glob("run_*.nc")} == stamps
    again = mc.load_results(campaign)
    assert np.array_equal(first["error"].values, again["error"].values)


@pytest.mark.skipif(not CHROMIUM.exists(), reason="chromium not installed")
def test_report_renders_in_headless_chromium(report, tmp_path):
    # a copy with a probe that counts the decoded images once the page has loaded
    probe = ("<script>window.addEventListener('load',function(){var im=document.images,ok=0;"
             "for(var i=0;i<im.length;i++){if(im[i].complete&&im[i].naturalWidth>0)ok++;}"
             "var p=document.createElement('p');p.id='probe';"
             "p.textContent='loaded '+ok+' of '+im.length;document.body.appendChild(p);});"
             "</script>")
    page = tmp_path / "probe.html"
    page.write_text(report.read_text(encoding="utf-8").replace("</body>", probe + "</body>"),
                    encoding="utf-8")
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
             "--disable-component-update", "--disable-sync", "--no-first-run",
             f"--user-data-dir={tmp_path / 'profile'}"]
    dom = subprocess.run([str(CHROMIUM), *flags, "--dump-dom", page.as_uri()],
                         capture_output=True, text=True, timeout=90)
    m = re.search(r'<p id="probe">loaded (\d+) of (\d+)</p>', dom.stdout)
    assert m, dom.stderr[-2000:]
    assert int(m.group(1)) == int(m.group(2)) == len(FIGURES)
    for name in FIGURES:
        assert f'id="fig-{name}"' in dom.stdout
    shot = tmp_path / "page.png"
    subprocess.run([str(CHROMIUM), *flags, "--window-size=1000,2000",
                    f"--screenshot={shot}", report.as_uri()],
                   capture_output=True, timeout=90, cwd=tmp_path)
    assert shot.exists() and shot.stat().st_size > 10_000
    shutil.rmtree(tmp_path / "profile", ignore_errors=True)


def test_report_warns_when_the_pooled_rmse_beats_the_pooled_bound(campaign, tmp_path):
    """Issue 12.3: a campaign whose pooled RMSE is below 0.85 × its pooled PCRB is flagged."""
    from magheading.analysis.montecarlo import load_results
    from magheading.analysis.report import render_report

    ds = load_results(campaign)
    err = ds["error"].sel(state="heading_mag")
    rms = float(np.sqrt((err.sel(time=err["time"] >= 60.0) ** 2).mean()))
    # a bound twice the pooled error: the report must say the simulator and the bound disagree
    ds["pcrb"] = ds["sigma"] * 0.0 + 2.0 * rms
    text = render_report(ds, after_s=60.0)
    assert "id='pcrb-warning'" in text and "cannot beat" in text
    ds["pcrb"] = ds["sigma"] * 0.0 + 0.5 * rms
    assert "id='pcrb-warning'" not in render_report(ds, after_s=60.0)
