"""The live dashboard: read-only, loopback by default, renders in headless Chromium and follows
a replay.  The browser test skips without /usr/bin/chromium, Debian's chromedriver or selenium;
no browser is ever downloaded."""

from __future__ import annotations

import json
import re
import shutil
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

from magheading.live.dashboard import Dashboard
from magheading.live.replay import ReplaySettings, replay
from magheading.live.session import LiveSettings, run_live
from magheading.live.source import SourceSettings
from magheading.record import FlightRecord

CHROMIUM = Path("/usr/bin/chromium")
DRIVER = Path("/usr/bin/chromedriver")


def _free_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_dashboard_is_read_only_on_loopback():
    dash = Dashboard(0)
    dash.start()
    try:
        assert dash.url.startswith("http://127.0.0.1:")
        page = urllib.request.urlopen(dash.url, timeout=5).read().decode()
        assert 'id="heading"' in page and "state.json" in page
        assert not re.search(r"(src|href)\s*=\s*['\"]?(https?:|//)", page)  # nothing from elsewhere
        assert 'fetch("state.json"' in page
        assert json.loads(urllib.request.urlopen(dash.url + "state.json", timeout=5).read()) == {}
        req = urllib.request.Request(dash.url + "state.json", data=b"{}", method="POST")
        with pytest.raises(urllib.error.HTTPError) as err:
            urllib.request.urlopen(req, timeout=5)
        assert err.value.code == 405
    finally:
        dash.stop()


@pytest.fixture(scope="module")
def short_flight() -> FlightRecord:
    from test_live import _flight  # the same simulated flight (simulated once per session)

    rec = _flight()
    return FlightRecord(rec.data.iloc[:600].reset_index(drop=True), dict(rec.meta))


@pytest.mark.skipif(not (CHROMIUM.exists() and DRIVER.exists()),
                    reason="chromium / chromium-driver not installed")
def test_dashboard_renders_in_chromium_and_follows_a_replay(short_flight, tmp_path):
    webdriver = pytest.importorskip("selenium.webdriver")
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service

    port = _free_port()
    events: list = []
    stop = threading.Event()
    settings = LiveSettings(SourceSettings(f"udpin:127.0.0.1:{port}"), tmp_path / "live.csv",
                            idle_exit_s=2.0, dashboard_port=0)
    res: dict = {}

    def live() -> None:
        try:
            res["s"] = run_live(settings, stop=stop, on_event=lambda k, m: events.append((k, m)))
        except Exception as exc:
            res["error"] = exc

    def play() -> None:
        replay(short_flight, ReplaySettings(f"udpout:127.0.0.1:{port}", speed=4.0,
                                            heartbeat_s=0.2, wait_peer_s=15.0),
               stop=stop.is_set)

    lt = threading.Thread(target=live)
    lt.start()
    time.sleep(0.2)
    pt = threading.Thread(target=play)
    pt.start()
    opts = Options()
    opts.binary_location = str(CHROMIUM)
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
              "--no-first-run", "--disable-background-networking", "--window-size=1100,900",
              f"--user-data-dir={tmp_path / 'profile'}"):
        opts.add_argument(a)
    driver = None
    try:
        end = time.monotonic() + 30
        url = None
        while url is None and time.monotonic() < end:
            url = next((m.split(" at ")[1] for k, m in events if k == "dashboard"), None)
            time.sleep(0.05)
        assert url is not None and url.startswith("http://127.0.0.1:"), events
        driver = webdriver.Chrome(service=Service(str(DRIVER)), options=opts)
        driver.set_page_load_timeout(20)
        driver.get(url)

        def text(el: str) -> str:
            return str(driver.find_element("id", el).text)

        end = time.monotonic() + 20
        while text("heading") in ("", "–") and time.monotonic() < end:
            time.sleep(0.1)
        first = text("heading")
        seen = {first}
        end = time.monotonic() + 8
        while len(seen) < 3 and time.monotonic() < end:
            time.sleep(0.3)
            seen.add(text("heading"))
        assert first not in ("", "–") and len(seen) >= 3, seen
        # the page polls at 4 Hz: a few more refreshes arrive within a couple of seconds
        end = time.monotonic() + 5
        while int(text("refreshes")) < 4 and time.monotonic() < end:
            time.sleep(0.1)
        assert int(text("refreshes")) >= 4
        float(text("sigma"))
        # the default anchored filter carries the lag/delay state: its value ± σ in seconds
        assert re.fullmatch(r"-?\d+\.\d{3} ± \d+\.\d{3} s", text("delay")), text("delay")
        assert driver.find_element("id", "plot-a").size["width"] > 100
        shot = tmp_path / "dash.png"
        driver.save_screenshot(str(shot))
        assert shot.stat().st_size > 10_000
    finally:
        if driver is not None:
            driver.quit()
        stop.set()
        pt.join(60)
        lt.join(30)
        shutil.rmtree(tmp_path / "profile", ignore_errors=True)
    assert "error" not in res, res.get("error")
