"""WebView: the feed and the HTTP server (uvicorn) on threads of their own, started beside the daemon."""

from __future__ import annotations

import ipaddress
import logging
import threading
import time
from pathlib import Path

from aoctl.core.errors import InputError
from aoctl.daemon.settings import DaemonSettings

log = logging.getLogger("aoctl.web")


def check_host(host: str, behind_proxy: bool) -> None:
    """Loopback only, unless a reverse proxy that authenticates stands in front (the page has no login)."""
    if host == "localhost":
        return
    try:
        loopback = ipaddress.ip_address(host).is_loopback
    except ValueError:
        raise InputError(f"daemon.web.host {host!r} is not an IP address (or localhost)") from None
    if not loopback and not behind_proxy:
        raise InputError(
            f"daemon.web.host {host} is beyond loopback: the page can move the mirror and has no login; serve it "
            "on 127.0.0.1 behind a reverse proxy that authenticates, and set daemon.web.behind_proxy = true"
        )


class WebView:
    """Serve the page at http://host:port/ until close(); `url` once started."""

    def __init__(self, daemon: DaemonSettings, run_root: str | Path, pixel_scale: float, layout, limits) -> None:
        try:
            import uvicorn  # noqa: F401
            from starlette.applications import Starlette  # noqa: F401
        except ImportError as e:
            raise InputError(f"the web view needs its extra: pip install 'aoctl[web]' ({e})") from None
        from .feed import Feed
        from .layout import electrode_geometry

        s = daemon.web
        check_host(s.host, s.behind_proxy)
        limit_info = {"min_v": limits.min_v, "max_v": limits.max_v, "safe_v": limits.safe_v}
        self.daemon, self.settings = daemon, s
        self.feed = Feed(daemon, s.refresh_hz, Path(run_root).expanduser(), pixel_scale,
                         electrode_geometry(layout), limit_info)  # fmt: skip
        self.url: str | None = None
        self._server = None
        self._app = None
        self._thread: threading.Thread | None = None

    def start(self, timeout_s: float = 10.0) -> str:
        import uvicorn

        from .app import make_app

        self.feed.start()
        self._app = make_app(self.feed, self.daemon)
        config = uvicorn.Config(self._app, host=self.settings.host, port=self.settings.port,
                                log_level="warning", lifespan="off")  # fmt: skip
        self._server = uvicorn.Server(config)
        self._thread = threading.Thread(target=self._server.run, name="aoctl-web", daemon=True)
        self._thread.start()
        deadline = time.monotonic() + timeout_s
        while not self._server.started:
            if not self._thread.is_alive() or time.monotonic() > deadline:
                raise InputError(f"the web view could not serve on {self.settings.host}:{self.settings.port}")
            time.sleep(0.02)
        port = self._server.servers[0].sockets[0].getsockname()[1]
        self.url = f"http://{self.settings.host}:{port}/"
        log.info("web view at %s", self.url)
        return self.url

    def close(self) -> None:
        self.feed.close()
        if self._server is not None:
            self._server.should_exit = True
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        if self._app is not None:
            self._app.state.sessions.close()
