"""The web view's HTTP side (Starlette): the page, its script, plotly.js from the installed plotly
package (nothing is fetched from elsewhere), the snapshot as server-sent events, and the operator's
commands.

Commands (POST /api/command, {"cmd": ..., arguments, "confirmed": true for what moves the mirror})
go to the daemon on a connection of the page's own session, so control taken from one page is that
page's, under the same ownership rules as every other client. Cross-site requests are refused: the
Origin (or Sec-Fetch-Site) must be this server's own, the body JSON, and the X-Aoctl-Token header
the session's token, which only a page served here can read (`csrf.py`).
"""

from __future__ import annotations

import asyncio
import math
from importlib import resources

from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.requests import Request
from starlette.responses import FileResponse, HTMLResponse, JSONResponse, Response, StreamingResponse
from starlette.routing import Route

from aoctl.daemon.client import DaemonError, DaemonUnavailable
from aoctl.daemon.settings import DaemonSettings

from .csrf import COOKIE, Sessions
from .feed import Feed

STATIC = resources.files("aoctl.bridge.web") / "static"

# what the page may ask of the daemon: command -> (moves the mirror, argument checks)
COMMANDS: dict[str, tuple[bool, dict]] = {
    "interaction.measure": (True, {}),
    "calibrate": (True, {"iterations": "iterations"}),
    "loop.start": (True, {}),
    "loop.stop": (True, {}),
    "loop.gain": (True, {"gain": "gain"}),
    "control.take": (False, {"force": "bool"}),
    "control.release": (False, {}),
    "job.cancel": (False, {"job": "str"}),
    "mirror.safe": (False, {}),
}


def _argument(kind: str, value):
    """`value` checked as `kind` (the daemon checks again): ValueError with what was expected."""
    if kind == "iterations" and type(value) is int and 1 <= value <= 100:
        return value
    if kind == "gain" and type(value) in (int, float) and math.isfinite(value) and 0 < value <= 1:
        return float(value)
    if kind == "bool" and type(value) is bool:
        return value
    if kind == "str" and type(value) is str and 0 < len(value) <= 64:
        return value
    expected = {"iterations": "a whole number 1..100", "gain": "a number in (0, 1]", "bool": "true or false",
                "str": "a job id"}[kind]  # fmt: skip
    raise ValueError(f"expected {expected}, got {value!r}")


def make_app(feed: Feed, daemon: DaemonSettings) -> Starlette:
    sessions = Sessions(daemon)

    async def page(request: Request) -> Response:
        session = sessions.of(request.cookies.get(COOKIE))
        html = (STATIC / "index.html").read_text().replace("{{token}}", session.token)
        response = HTMLResponse(html, headers={"Cache-Control": "no-store"})
        response.set_cookie(COOKIE, session.id, httponly=True, samesite="strict", path="/")
        return response

    async def script(request: Request) -> Response:
        return FileResponse(str(STATIC / "app.js"), media_type="text/javascript")

    async def plotly(request: Request) -> Response:
        path = resources.files("plotly") / "package_data" / "plotly.min.js"
        return FileResponse(str(path), media_type="text/javascript", headers={"Cache-Control": "max-age=86400"})

    async def snapshot(request: Request) -> Response:
        return Response(feed.latest()[1], media_type="application/json")

    async def stream(request: Request) -> Response:
        async def events():
            last = -1
            while not await request.is_disconnected():
                seq, text = feed.latest()
                if seq != last:
                    last = seq
                    yield f"data: {text}\n\n"
                else:
                    yield ": keep-alive\n\n"
                await asyncio.sleep(feed.period / 2)

        return StreamingResponse(events(), media_type="text/event-stream", headers={"Cache-Control": "no-cache"})

    def refuse(status: int, message: str) -> Response:
        return JSONResponse({"ok": False, "message": message}, status_code=status)

    async def command(request: Request) -> Response:
        """One command of COMMANDS as this page's session; cross-site requests and unconfirmed moves refused."""
        session, why = sessions.check(request)
        if session is None:
            return refuse(403, why)
        try:
            doc = await request.json()
            if not isinstance(doc, dict):
                raise TypeError
        except (ValueError, TypeError):
            return refuse(400, 'send a JSON object: {"cmd": ..., arguments}')
        cmd = doc.pop("cmd", None)
        confirmed = doc.pop("confirmed", False) is True
        if cmd not in COMMANDS:
            return refuse(400, f"the page does not send {cmd!r}; it sends {', '.join(COMMANDS)}")
        moves, kinds = COMMANDS[cmd]
        unknown = set(doc) - set(kinds)
        if unknown:
            return refuse(400, f"{cmd} takes {', '.join(kinds) or 'no arguments'}, not {', '.join(sorted(unknown))}")
        try:
            arguments = {k: _argument(kinds[k], v) for k, v in doc.items()}
        except ValueError as e:
            return refuse(400, f"{cmd}: {e}")
        if moves and not confirmed:
            return refuse(400, f"{cmd} moves the mirror: confirm it")
        try:
            result = await run_in_threadpool(session.send, cmd, arguments)
        except (DaemonError, DaemonUnavailable) as e:
            return refuse(409, str(e))
        return JSONResponse({"ok": True, "result": result})

    async def whoami(request: Request) -> Response:
        """This page's session as the daemon names it, and whether it holds control."""
        session, why = sessions.check(request)
        if session is None:
            return refuse(403, why)
        try:
            control = (await run_in_threadpool(session.send, "status", {}))["control"]
        except (DaemonError, DaemonUnavailable) as e:
            return refuse(409, str(e))
        return JSONResponse({"ok": True, "control": control})

    app = Starlette(
        routes=[
            Route("/", page),
            Route("/app.js", script),
            Route("/plotly.min.js", plotly),
            Route("/api/snapshot", snapshot),
            Route("/api/stream", stream),
            Route("/api/command", command, methods=["POST"]),
            Route("/api/whoami", whoami, methods=["POST"]),
        ],
    )
    app.state.sessions = sessions  # WebView.close closes them (their daemon connections, control released)
    return app
