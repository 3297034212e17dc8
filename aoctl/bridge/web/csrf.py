"""The web view's sessions: one daemon connection per page session, and the checks that refuse a
request another site's page makes the operator's browser send (cross-site request forgery).

A session is a random id in an HttpOnly, SameSite=Strict cookie; its token (an HMAC of the id under
a key made at start) is written into the page it came with. A command must carry that token in the
X-Aoctl-Token header, as JSON, from this server's own origin: a foreign page can make the browser
send the cookie, but it can neither read the token nor set a custom header or a JSON body without a
CORS preflight, which this server never grants.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
import threading
from collections import OrderedDict
from dataclasses import dataclass
from urllib.parse import urlsplit

from starlette.requests import Request

from aoctl.daemon.client import ReconnectingClient
from aoctl.daemon.settings import DaemonSettings

COOKIE = "aoctl_session"
TOKEN_HEADER = "x-aoctl-token"
MAX_SESSIONS = 64  # pages open at once; the oldest session beyond is closed (its control released)


@dataclass
class Session:
    id: str
    token: str
    client: ReconnectingClient  # this session's own connection: control taken here stays with it

    def send(self, cmd: str, arguments: dict) -> dict:
        """The daemon's result on this session's own connection."""
        return self.client.request(cmd, **arguments)

    def close(self) -> None:
        """Release control if this session holds it, then close its connection."""
        if self.client.connected:
            try:
                if self.client.request("status", timeout_s=1.0)["control"]["you_hold"]:
                    self.client.request("control.release", timeout_s=1.0)
            except Exception:  # noqa: BLE001 - closing anyway; the daemon's lease ends a held control
                pass
        self.client.close()


class Sessions:
    def __init__(self, daemon: DaemonSettings) -> None:
        self.daemon = daemon
        self._key = secrets.token_bytes(32)
        self._sessions: OrderedDict[str, Session] = OrderedDict()
        self._lock = threading.Lock()

    def _token(self, sid: str) -> str:
        return hmac.new(self._key, sid.encode(), hashlib.sha256).hexdigest()

    def of(self, sid: str | None) -> Session:
        """The session of this cookie, or a new one (the page sets its cookie)."""
        with self._lock:
            if sid is not None and sid in self._sessions:
                self._sessions.move_to_end(sid)
                return self._sessions[sid]
            sid = secrets.token_urlsafe(24)
            session = self._sessions[sid] = Session(sid, self._token(sid), ReconnectingClient(self.daemon))
            evicted = self._sessions.popitem(last=False)[1] if len(self._sessions) > MAX_SESSIONS else None
        if evicted is not None:
            evicted.close()
        return session

    def check(self, request: Request) -> tuple[Session | None, str]:
        """(the request's session, "") when it comes from a page of this server, else (None, why)."""
        host = request.headers.get("host", "")
        if self.daemon.web.behind_proxy and "x-forwarded-host" in request.headers:
            host = request.headers["x-forwarded-host"]
        origin = request.headers.get("origin")
        if origin is not None and urlsplit(origin).netloc != host:
            return None, f"a request from {origin} is refused: only this view's own page may send commands"
        site = request.headers.get("sec-fetch-site")
        if origin is None and site not in (None, "same-origin"):
            return None, f"a {site} request is refused: only this view's own page may send commands"
        if request.headers.get("content-type", "").split(";")[0].strip() != "application/json":
            return None, "commands are application/json"
        sid, token = request.cookies.get(COOKIE), request.headers.get(TOKEN_HEADER, "")
        with self._lock:
            session = self._sessions.get(sid) if sid is not None else None
        if session is None or not hmac.compare_digest(token, session.token):
            return None, "no valid session token: reload the page"
        return session, ""

    def close(self) -> None:
        with self._lock:
            sessions, self._sessions = list(self._sessions.values()), OrderedDict()
        for session in sessions:
            session.close()
