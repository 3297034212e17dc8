"""The live web view: its parts on their own, and the page in a real headless Chromium against a daemon."""

import json
import math
import os
import shutil
import socket
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

from aoctl.bridge.web import check_host
from aoctl.bridge.web.feed import latest_focal, to_json, wavefront_map
from aoctl.bridge.web.layout import electrode_geometry
from aoctl.config import load_config
from aoctl.core.errors import InputError
from drivers.mirror import ElectrodeLayout

from .daemon_rig import start_process, wait_ready, write_config

CHROMIUM, CHROMEDRIVER = "/usr/bin/chromium", "/usr/bin/chromedriver"


def test_the_page_is_served_on_loopback_unless_a_proxy_stands_in_front():
    check_host("127.0.0.1", False)
    check_host("localhost", False)
    with pytest.raises(InputError, match="beyond loopback"):
        check_host("0.0.0.0", False)
    check_host("0.0.0.0", True)
    with pytest.raises(InputError, match="not an IP address"):
        check_host("example.org", True)


def test_the_electrodes_are_drawn_where_the_layout_puts_them():
    layout = ElectrodeLayout()
    g = electrode_geometry(layout)
    assert len(g["x"]) == len(g["y"]) == layout.n_electrodes
    radii = [math.hypot(x, y) for x, y in zip(g["x"], g["y"], strict=True)]
    assert radii[-1] == 0.0  # the solid curvature electrode at the centre
    assert all(r0 <= r <= r1 for r, (r0, r1, _, _) in zip(radii, layout.segments(), strict=False))
    assert g["outline_x"].count(None) == layout.n_segmented


def test_maps_and_snapshots_carry_no_nan_the_browser_cannot_parse():
    m = wavefront_map([0, 0, 0, 0.1, 0, 0.05])
    flat = [v for row in m["map"] for v in row]
    assert None in flat and m["rms"] == pytest.approx(math.hypot(0.1, 0.05))
    assert json.loads(to_json({"a": float("nan"), "b": [float("inf"), 1.0]})) == {"a": None, "b": [None, 1.0]}


def test_the_focal_spot_is_the_newest_frames_file_of_the_newest_run(tmp_path):
    from .test_report import _run_dir

    run = _run_dir(tmp_path)  # tmp_path/run with frames/, the last written "final"
    assert latest_focal(tmp_path / "missing", 0.25, {}) is None
    cache: dict = {}
    f = latest_focal(tmp_path, 0.25, cache)
    assert f["run"] == run.name and f["acquisition"] == "final"
    assert 0.9 < f["strehl"] <= 1.05  # 0.012 waves of defocus
    top = max(v for row in f["log_image"] for v in row)
    assert top == 0.0 and min(v for row in f["log_image"] for v in row) >= -f["decades"]
    assert latest_focal(tmp_path, 0.25, cache) is f  # unchanged file: not read again


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _post(url: str, doc) -> tuple[int, dict]:
    req = urllib.request.Request(url, data=json.dumps(doc).encode(), headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


@pytest.fixture
def web_daemon(tmp_path):
    port = _free_port()
    path = write_config(tmp_path, extra=f"web = {{enabled = true, port = {port}}}")
    process = start_process(path)
    try:
        wait_ready(path, process)
        yield load_config(path), f"http://127.0.0.1:{port}/", process
    finally:
        process.terminate()
        process.wait(30)


def _browser(tmp_path):
    if not (Path(CHROMIUM).exists() and Path(CHROMEDRIVER).exists()):
        if os.environ.get("AOCTL_REQUIRE_BROWSER"):
            pytest.fail(f"{CHROMIUM} and {CHROMEDRIVER} are needed (Debian: apt-get install chromium chromium-driver)")
        pytest.skip("no Chromium here (Debian: apt-get install chromium chromium-driver)")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--window-size=1600,1400", f"--user-data-dir={tmp_path / 'chromium'}"):  # fmt: skip
        options.add_argument(flag)
    return webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)


def _until(condition, timeout_s: float = 60.0, what: str = ""):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.2)
    raise AssertionError(f"not within {timeout_s:g} s: {what}")


@pytest.mark.slow
def test_the_page_shows_the_loop_and_a_calibration_live_and_cancels_it(web_daemon, tmp_path):
    from aoctl.daemon.client import DaemonClient

    config, url, _ = web_daemon
    browser = _browser(tmp_path)
    text = lambda element: browser.find_element("id", element).text  # noqa: E731
    drawn = lambda plot: browser.execute_script(  # noqa: E731 - traces Plotly drew in that panel
        f"const d = document.getElementById('{plot}'); return d.data ? d.data.length : 0"
    )
    try:
        page = urllib.request.urlopen(url, timeout=10).read().decode()
        assert "http" not in page and 'src="/plotly.min.js"' in page  # nothing fetched from elsewhere
        browser.get(url)
        _until(lambda: text("connection") == "connected", what="the page connected")
        first = int(text("seq"))
        _until(lambda: int(text("seq")) >= first + 2, what="live updates")
        with DaemonClient(config.daemon) as c:
            c.wait_job(c.request("interaction.measure")["job"])
            c.request("loop.start")
            _until(lambda: text("loop-state") == "running", what="the loop shown running")
            _until(lambda: drawn("spots-plot") and drawn("wavefront-plot") and drawn("mirror-plot"), what="plots")
            job = c.request("calibrate", iterations=6)["job"]
            _until(lambda: job in text("job"), what="the running calibration shown")
            _until(lambda: drawn("focal-plot"), what="its focal spot")
            shot = tmp_path / "web_view.png"
            browser.save_screenshot(str(shot))
            out = Path(os.environ.get("AOCTL_ARTIFACTS", tmp_path))
            out.mkdir(parents=True, exist_ok=True)
            if out != tmp_path:
                shutil.copy(shot, out / "web_view.png")
            print(f"screenshot of the web view during a calibration: {out / 'web_view.png'}")
            browser.find_element("id", "cancel").click()
            _until(lambda: "cancel sent" in text("cancel-result"), what="the cancel sent")
            info = _until(lambda: (lambda i: i if i["state"] != "running" else None)(c.request("job.status", job=job)),
                          timeout_s=120, what="the job ended")  # fmt: skip
            assert info["state"] == "cancelled"
            _until(lambda: text("job") == "none", what="the page shows no job")
            _until(lambda: "cancelled" in text("events"), what="the event listed")
    finally:
        browser.quit()


@pytest.mark.slow
def test_a_cancel_from_the_page_is_refused_while_another_client_holds_control(web_daemon):
    from aoctl.daemon.client import DaemonClient

    config, url, _ = web_daemon
    assert _post(url + "api/cancel", {"nope": 1})[0] == 400
    with DaemonClient(config.daemon) as holder:
        holder.request("control.take")
        job = holder.request("interaction.measure")["job"]
        code, doc = _post(url + "api/cancel", {"job": job})
        assert code == 409 and "holds control" in doc["message"]
        assert holder.wait_job(job)["state"] == "done"
