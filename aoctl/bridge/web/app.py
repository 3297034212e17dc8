"""The web view's HTTP side (Starlette): the page, its script, plotly.js from the installed plotly
package (nothing is fetched from elsewhere), the snapshot as server-sent events, and job cancel."""

from __future__ import annotations

import asyncio
from importlib import resources

from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, Response, StreamingResponse
from starlette.routing import Route

from aoctl.daemon.client import DaemonClient, DaemonError, DaemonUnavailable
from aoctl.daemon.settings import DaemonSettings

from .feed import Feed

STATIC = resources.files("aoctl.bridge.web") / "static"


def make_app(feed: Feed, daemon: DaemonSettings) -> Starlette:
    async def page(request: Request) -> Response:
        return FileResponse(str(STATIC / "index.html"), media_type="text/html")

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

    async def cancel(request: Request) -> Response:
        """Cancel the running job as this view's client: refused, like any client's, while another holds
        control."""
        try:
            job = (await request.json())["job"]
            if not isinstance(job, str):
                raise TypeError
        except (ValueError, KeyError, TypeError):
            return JSONResponse({"ok": False, "message": 'send {"job": "<id>"}'}, status_code=400)

        def send() -> dict:
            with DaemonClient(daemon, timeout_s=5.0) as c:
                return c.request("job.cancel", job=job)

        try:
            return JSONResponse({"ok": True, "result": await run_in_threadpool(send)})
        except (DaemonError, DaemonUnavailable) as e:
            return JSONResponse({"ok": False, "message": str(e)}, status_code=409)

    return Starlette(
        routes=[
            Route("/", page),
            Route("/app.js", script),
            Route("/plotly.min.js", plotly),
            Route("/api/snapshot", snapshot),
            Route("/api/stream", stream),
            Route("/api/cancel", cancel, methods=["POST"]),
        ]
    )
