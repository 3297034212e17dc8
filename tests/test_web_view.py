"""The live web view: its parts on their own, and the page in a real headless Chromium against a daemon."""

import json
import math
import os
import re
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
from .run_rig import run_dir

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
    run = run_dir(tmp_path)  # tmp_path/run with frames/, the last written "final"
    assert latest_focal(tmp_path / "missing", 0.25, {}) is None
    cache: dict = {}
    f = latest_focal(tmp_path, 0.25, cache)
    assert f["run"] == run.name and f["acquisition"] == "final"
    assert (f["strehl"], f["strehl_uncertainty"]) == (0.985, 0.004)  # the calibration's own number, recorded
    top = max(v for row in f["log_image"] for v in row)
    assert top == 0.0 and min(v for row in f["log_image"] for v in row) >= -f["decades"]
    assert latest_focal(tmp_path, 0.25, cache) is f  # unchanged file: not read again


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Page:
    """What a browser holds after loading the view: its session cookie and the token in the page."""

    def __init__(self, url: str) -> None:
        self.url = url
        with urllib.request.urlopen(url, timeout=10) as r:
            self.cookie = r.headers["Set-Cookie"].split(";")[0]
            html = r.read().decode()
        self.token = re.search(r'name="aoctl-token" content="([0-9a-f]+)"', html).group(1)

    def post(self, path: str, doc, **headers) -> tuple[int, dict]:
        sent = {"Content-Type": "application/json", "Cookie": self.cookie, "X-Aoctl-Token": self.token,
                "Origin": self.url.rstrip("/"), **headers}  # fmt: skip
        return _post(self.url + path, doc, {k: v for k, v in sent.items() if v is not None})


def _post(url: str, doc, headers: dict | None = None) -> tuple[int, dict]:
    body = doc if isinstance(doc, bytes) else json.dumps(doc).encode()
    req = urllib.request.Request(url, data=body, headers=headers or {"Content-Type": "application/json"})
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
            browser.find_element("id", "measure").click()  # from the page, confirmed in its dialog
            browser.switch_to.alert.accept()
            _until(lambda: "measure the interaction matrix: sent" in text("command-result"), what="the measure sent")
            _until(lambda: c.request("status")["loop"]["interaction_matrix"], timeout_s=120, what="the matrix")
            _until(lambda: text("job") == "none", what="the measurement ended")
            c.request("loop.start")
            _until(lambda: text("loop-state") == "running", what="the loop shown running")
            _until(lambda: drawn("spots-plot") and drawn("wavefront-plot") and drawn("mirror-plot"), what="plots")
            job = c.request("calibrate", iterations=6)["job"]
            _until(lambda: job in text("job"), what="the running calibration shown")
            _until(lambda: text("loop-state") == "closed by the calibrate job", what="the loop shown as the job's")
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
    page = Page(url)
    assert page.post("api/command", {"cmd": "job.cancel", "nope": 1})[0] == 400
    with DaemonClient(config.daemon) as holder:
        holder.request("control.take")
        job = holder.request("interaction.measure")["job"]
        code, doc = page.post("api/command", {"cmd": "job.cancel", "job": job})
        assert code == 409 and "holds control" in doc["message"]
        assert holder.wait_job(job)["state"] == "done"


@pytest.mark.slow
def test_the_page_refuses_cross_site_requests_and_operates_under_the_ownership_rules(web_daemon):
    from aoctl.daemon.client import DaemonClient

    config, url, _ = web_daemon
    a, b = Page(url), Page(url)
    assert a.cookie != b.cookie and a.token != b.token
    safe = {"cmd": "mirror.safe"}
    # forged: a foreign page's POST (its Origin, a simple text/plain body), no token, another session's token
    assert a.post("api/command", safe, Origin="http://evil.example")[0] == 403
    code, doc = a.post("api/command", json.dumps(safe).encode(), **{"Content-Type": "text/plain"})
    assert code == 403 and "application/json" in doc["message"]
    assert a.post("api/command", safe, **{"X-Aoctl-Token": None})[0] == 403
    assert a.post("api/command", safe, **{"X-Aoctl-Token": b.token})[0] == 403
    assert a.post("api/command", safe, Origin=None, **{"Sec-Fetch-Site": "cross-site"})[0] == 403
    assert _post(url + "api/command", safe)[0] == 403  # no session at all
    # what moves the mirror needs its confirmation; bad arguments are refused before the daemon
    code, doc = a.post("api/command", {"cmd": "loop.start"})
    assert code == 400 and "confirm" in doc["message"]
    for bad in ({"cmd": "calibrate", "iterations": 2.5, "confirmed": True},
                {"cmd": "loop.gain", "gain": float("nan"), "confirmed": True},
                {"cmd": "shutdown", "confirmed": True}):  # fmt: skip
        assert a.post("api/command", bad)[0] == 400, bad
    # a calibration asked of a daemon with no interaction matrix measures one first
    code, doc = a.post("api/command", {"cmd": "calibrate", "iterations": 1, "confirmed": True})
    assert code == 200, doc
    with DaemonClient(config.daemon) as other:
        assert other.wait_job(doc["result"]["job"])["state"] == "done"
        assert other.request("status")["loop"]["interaction_matrix"] is True
        # control: taken by page a, it is a's; page b and other clients are refused what moves the mirror
        assert a.post("api/command", {"cmd": "control.take"})[0] == 200
        code, doc = b.post("api/command", {"cmd": "loop.start", "confirmed": True})
        assert code == 409 and "holds control" in doc["message"]
        with pytest.raises(Exception, match="not_controller"):
            other.request("loop.gain", gain=0.3)
        assert a.post("api/command", {"cmd": "loop.gain", "gain": 0.45, "confirmed": True})[0] == 200
        assert other.request("status")["loop"]["gain"] == 0.45
        assert b.post("api/command", safe)[0] == 200  # the emergency stop: anyone, always
        assert a.post("api/command", {"cmd": "control.release"})[0] == 200
        assert b.post("api/command", {"cmd": "loop.gain", "gain": 0.6, "confirmed": True})[0] == 200
