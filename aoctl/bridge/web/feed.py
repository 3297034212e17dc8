"""The web view's data: one snapshot of the daemon, kept fresh by polling its read-only commands and
listening to its telemetry (the same protocol any facility client uses)."""

from __future__ import annotations

import copy
import json
import logging
import math
import threading
import time
from collections import deque
from pathlib import Path

import numpy as np

from aoctl.daemon.client import DaemonError, DaemonUnavailable, ReconnectingClient, subscribe
from aoctl.daemon.settings import DaemonSettings

log = logging.getLogger("aoctl.web")

HISTORY = 600  # loop statistics kept for the residual plot
EVENTS = 40  # events listed
MAP_PX = 48  # wavefront maps' sampling across the pupil
FOCAL_CROP_PX = 24  # +- this many focal pixels about the spot's centre
FOCAL_DECADES = 4  # the focal image's log scale spans this many decades below its peak


def to_json(doc: dict) -> str:
    """JSON without NaN or infinities (the browser's JSON.parse refuses them): those become null."""
    try:
        return json.dumps(doc, separators=(",", ":"), allow_nan=False)
    except ValueError:  # the slow path, only when a non-finite number is there

        def clean(x):
            if isinstance(x, float) and not math.isfinite(x):
                return None
            if isinstance(x, dict):
                return {k: clean(v) for k, v in x.items()}
            if isinstance(x, list):
                return [clean(v) for v in x]
            return x

        return json.dumps(clean(doc), separators=(",", ":"))


def _finite(a: np.ndarray) -> list:
    """Nested lists with NaN as None (JSON null): a map's outside of the pupil."""
    rounded = np.round(np.asarray(a, float), 5).astype(object)
    rounded[~np.isfinite(np.asarray(a, float))] = None
    return rounded.tolist()


def wavefront_map(coefficients: list[float]) -> dict:
    from aoctl.control.wfs import modes_to_map
    from aoctl.core.optics.metrics import wavefront_rms

    c = np.asarray(coefficients, float)
    if c.size == 0:
        c = np.zeros(3)
    w = modes_to_map(c, MAP_PX)
    return {"map": _finite(w), "rms": float(wavefront_rms(c)), "pv": float(np.nanmax(w) - np.nanmin(w))}


def _strehl_history(job: str | None) -> dict:
    """A calibration job's Strehl per iteration as the page plots it: estimated, its uncertainty, true."""
    return {"job": job, "iteration": [], "estimated": [], "uncertainty": [], "true": []}


def latest_focal(run_root: Path, pixel_scale: float, seen: dict) -> dict | None:
    """The newest in-focus image any calibration wrote under run_root: log10 of its peak fraction in a crop,
    the Strehl estimate and uncertainty the calibration recorded with it, and which run and acquisition it is.
    `seen` caches by file."""
    if not run_root.is_dir():
        return None
    runs = sorted((d for d in run_root.iterdir() if (d / "frames").is_dir()), key=lambda d: d.name)
    if not runs:
        return None
    files = sorted((runs[-1] / "frames").glob("*.npz"), key=lambda f: f.stat().st_mtime)
    if not files:
        return None
    path = files[-1]
    key = (str(path), path.stat().st_mtime_ns)
    if seen.get("key") == key:
        return seen["value"]
    from aoctl.control.report.record import focus_image, recorded_strehl
    from aoctl.core.errors import InputError

    try:
        image = focus_image(path)
        strehl, uncertainty = recorded_strehl(path)
    except InputError as e:  # being written, or not ours: say so, keep the last one
        log.debug("focal image not read: %s", e)
        return seen.get("value")
    r, c = np.unravel_index(np.argmax(image), image.shape)
    r = int(np.clip(r, FOCAL_CROP_PX, image.shape[0] - FOCAL_CROP_PX))
    c = int(np.clip(c, FOCAL_CROP_PX, image.shape[1] - FOCAL_CROP_PX))
    crop = image[r - FOCAL_CROP_PX : r + FOCAL_CROP_PX, c - FOCAL_CROP_PX : c + FOCAL_CROP_PX]
    log_image = np.log10(np.maximum(crop / crop.max(), 10.0**-FOCAL_DECADES))
    value = {
        "log_image": _finite(log_image),
        "strehl": strehl,
        "strehl_uncertainty": uncertainty,
        "run": runs[-1].name,
        "acquisition": path.stem,
        "half_width_lambda_d": FOCAL_CROP_PX * pixel_scale,
        "decades": FOCAL_DECADES,
    }
    seen.update(key=key, value=value)
    return value


class Feed:
    """A snapshot of the daemon for the page, refreshed every 1/refresh_hz s on a thread of its own."""

    def __init__(self, daemon: DaemonSettings, refresh_hz: float, run_root: Path, pixel_scale: float, layout: dict,
                 limits: dict) -> None:  # fmt: skip
        self.daemon, self.period = daemon, 1.0 / refresh_hz
        self.run_root, self.pixel_scale = Path(run_root), pixel_scale
        self.static = {"layout": layout, "limits": limits}
        self._lock = threading.Lock()
        self._encoded = (0, to_json({"connected": False, "seq": 0}))  # (seq, JSON): made once per refresh
        self._residual: deque = deque(maxlen=HISTORY)
        self._events: deque = deque(maxlen=EVENTS)
        self._strehl: dict = _strehl_history(None)
        self._focal_cache: dict = {}
        self._stop = threading.Event()
        self._threads = [
            threading.Thread(target=self._poll, name="aoctl-web-poll", daemon=True),
            threading.Thread(target=self._listen, name="aoctl-web-telemetry", daemon=True),
        ]

    def start(self) -> None:
        for t in self._threads:
            t.start()

    def close(self) -> None:
        self._stop.set()

    def latest(self) -> tuple[int, str]:
        """(seq, the snapshot as JSON): what every page reads, made once per refresh."""
        return self._encoded

    # --- telemetry ---------------------------------------------------------------------
    def _listen(self) -> None:
        while not self._stop.is_set():
            try:
                topics = ["loop", "event", "calibration", "job", "heartbeat"]  # the heartbeat: 1 Hz, even idle
                for topic, m in subscribe(self.daemon, topics, timeout_s=5.0):
                    self._take(topic, m)
                    if self._stop.is_set():
                        return
            except Exception as e:  # noqa: BLE001 - the view lives on; it shows the daemon as unreachable
                log.warning("web view: telemetry: %s", e)
                self._stop.wait(1.0)

    def _take(self, topic: str, m: dict) -> None:
        with self._lock:
            if topic == "loop":
                self._residual.append((m["time"], m.get("residual_rms_px"), m.get("residual_rms_waves")))
            elif topic == "event":
                self._events.appendleft({k: m.get(k) for k in ("time", "level", "kind", "message")})
            elif topic == "calibration":
                s = self._strehl
                if m["state"] == "started" or m["job"] != s["job"]:
                    self._strehl = s = _strehl_history(m["job"])
                if m["state"] == "iteration":
                    s["iteration"].append(m["iteration"])
                    s["estimated"].append(m["strehl"])
                    s["uncertainty"].append(m.get("strehl_uncertainty"))
                    s["true"].append(m.get("true_strehl"))

    # --- polling -----------------------------------------------------------------------
    def _poll(self) -> None:
        client = ReconnectingClient(self.daemon, timeout_s=2.0)  # connects afresh after a timeout
        try:
            while not self._stop.is_set():
                t0 = time.monotonic()
                try:
                    fresh = self._read(client)
                except (DaemonUnavailable, DaemonError) as e:
                    fresh = {"connected": False, "error": str(e)}
                fresh["seq"] = self._encoded[0] + 1
                with self._lock:
                    fresh["residual"] = [list(r) for r in self._residual]
                    fresh["events"] = list(self._events)
                    fresh["strehl_history"] = copy.deepcopy(self._strehl)
                self._encoded = (fresh["seq"], to_json(fresh))
                self._stop.wait(max(0.0, self.period - (time.monotonic() - t0)))
        finally:
            client.close()

    def _read(self, client: ReconnectingClient) -> dict:
        status = client.request("status")
        out = {"connected": True, "time": time.time(), "status": status, **self.static}
        out["mirror"] = client.request("mirror.get")
        out["reference"] = wavefront_map(client.request("reference.get")["coefficients"])
        if status["loop"]["interaction_matrix"]:
            try:
                slopes = client.request("wfs.slopes")
                out["spots"] = {
                    "row": [a + b for a, b in zip(slopes["spot_row_px"], slopes["slopes_row_px"], strict=True)],
                    "col": [a + b for a, b in zip(slopes["spot_col_px"], slopes["slopes_col_px"], strict=True)],
                    "valid": slopes["valid"],
                }
                out["wavefront"] = wavefront_map(client.request("wfs.wavefront")["coefficients"])
            except DaemonError as e:  # busy: a job's first frames are its own
                out["wfs_note"] = str(e)
        out["focal"] = latest_focal(self.run_root, self.pixel_scale, self._focal_cache)
        return out
