"""The live web view: a page served beside `aoctl serve`, fed by the daemon's own protocol.

`feed.Feed` is a daemon client (commands and telemetry, like the EPICS bridge) that keeps one
snapshot of what a person wants to see; `app.make_app` serves the page, the snapshot as
server-sent events, and the operator's commands on a daemon connection per page session,
guarded against cross-site requests (`csrf.Sessions`); `server.WebView` runs it on a thread.
"""

from .server import WebView, check_host

__all__ = ["WebView", "check_host"]
