"""Who may talk to the daemon: loopback by default, CURVE with an allow-list beyond it.

Keys are zmq.auth certificate files: NAME.key (public) and NAME.key_secret (both keys),
made by `aoctl keys generate`.  The daemon authorises clients whose NAME.key lies in
`authorized_clients`; a client needs its own secret file and the daemon's public one.
The folder is read again when it changes (checked every second, and at once on SIGHUP):
a key removed from it is refused on new connections and its open connections' requests
are answered `not_authorized` from then on.
"""

from __future__ import annotations

import ipaddress
import logging
import re
from collections.abc import Callable
from pathlib import Path

import zmq
import zmq.auth
from zmq.auth.thread import ThreadAuthenticator

from aoctl.core.errors import InputError

from .settings import CurveSettings, DaemonSettings

log = logging.getLogger("aoctl.security")


def is_local(endpoint: str) -> bool:
    """ipc://, inproc:// and tcp:// on a loopback address are local; everything else is not."""
    if endpoint.startswith(("ipc://", "inproc://")):
        return True
    m = re.fullmatch(r"tcp://(\[[^\]]+\]|[^:]+):(\d+|\*)", endpoint)
    if not m:
        return False
    host = m.group(1).strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name or "*": not provably loopback
        return False


def _load(path: str | None, what: str, secret: bool) -> tuple[bytes, bytes | None]:
    if not path:
        raise InputError(f"CURVE needs {what}")
    p = Path(path).expanduser()
    if not p.is_file():
        raise InputError(f"{p}: no such key file ({what})")
    try:
        public, secret_key = zmq.auth.load_certificate(p)
    except (ValueError, OSError) as e:
        raise InputError(f"{p}: not a key file ({e})") from None
    if secret and secret_key is None:
        raise InputError(f"{p}: holds no secret key; give the NAME.key_secret file ({what})")
    return public, secret_key


class ServerSecurity:
    """Checks the endpoints and, with CURVE, runs the authenticator; `configure(socket)` before bind."""

    def __init__(self, context: zmq.Context, config: DaemonSettings, endpoints: list[str]) -> None:
        curve: CurveSettings = config.curve
        self.authenticator: ThreadAuthenticator | None = None
        self._keys: tuple[bytes, bytes] | None = None
        remote = [e for e in endpoints if not is_local(e)]
        if remote and not curve.enabled and not config.insecure_remote:
            raise InputError(
                f"{remote[0]} is not a loopback address: enable [daemon.curve] (keys from 'aoctl keys generate') "
                "or set daemon.insecure_remote = true on an isolated network"
            )
        if not curve.enabled:
            return
        public, secret = _load(curve.server_secret_key, "daemon.curve.server_secret_key", secret=True)
        clients = Path(curve.authorized_clients or "").expanduser()
        if not curve.authorized_clients or not clients.is_dir():
            raise InputError(f"daemon.curve.authorized_clients: {clients} is not a folder of client .key files")
        if not list(clients.glob("*.key")):
            raise InputError(f"daemon.curve.authorized_clients: {clients} holds no .key file; no client could connect")
        self._keys = (public, secret)
        self._clients = clients
        self._listing: tuple | None = None  # None: not read yet
        self.authorized: frozenset[str] = frozenset()  # z85 public keys
        self.authenticator = ThreadAuthenticator(context)
        self.authenticator.start()
        self.refresh()
        # the authenticator asks `callback` at each CURVE handshake: it sees the set of the last refresh
        self.authenticator.configure_curve_callback(domain="*", credentials_provider=self)

    def callback(self, domain: str, client_key: bytes) -> bool:
        """The ZAP decision for a connecting client (its z85 public key)."""
        return client_key.decode() in self.authorized

    def _list(self) -> tuple:
        try:
            stats = ((p.name, p.stat()) for p in self._clients.glob("*.key"))
            return tuple(sorted((name, st.st_mtime_ns, st.st_size) for name, st in stats))
        except OSError:  # the folder went away: nobody is authorised
            return ()

    def refresh(self) -> bool:
        """Read `authorized_clients` again if it changed; True when it did."""
        if self.authenticator is None:
            return False
        listing = self._list()
        if listing == self._listing:
            return False
        keys = set()
        for name, *_ in listing:
            try:
                public, _ = zmq.auth.load_certificate(self._clients / name)
            except (ValueError, OSError) as e:
                log.warning("authorized_clients: %s skipped (%s)", name, e)
                continue
            keys.add(public.decode())
        gone, added = self.authorized - keys, keys - self.authorized
        self.authorized, self._listing = frozenset(keys), listing
        if gone or added:
            log.info("authorized_clients: %d keys (%d removed, %d added)", len(keys), len(gone), len(added))
        return True

    def allows(self, client_key: str) -> bool:
        """Whether a CURVE client (its z85 key) is still authorised; True without CURVE."""
        return self.authenticator is None or client_key in self.authorized

    def configure(self, socket: zmq.Socket) -> None:
        if self._keys is not None:
            socket.curve_publickey, socket.curve_secretkey = self._keys
            socket.curve_server = True

    def stop(self) -> None:
        if self.authenticator is not None:
            self.authenticator.stop()


def client_configure(config: DaemonSettings) -> Callable[[zmq.Socket], None]:
    """What a client does to its socket before connect: CURVE when it has keys configured."""
    if not config.client_secret_key and not config.server_public_key:
        return lambda socket: None
    public, secret = _load(config.client_secret_key, "daemon.client_secret_key", secret=True)
    server, _ = _load(config.server_public_key, "daemon.server_public_key", secret=False)

    def configure(socket: zmq.Socket) -> None:
        socket.curve_publickey, socket.curve_secretkey, socket.curve_serverkey = public, secret, server

    return configure


def generate_keys(folder: str | Path, name: str) -> tuple[Path, Path]:
    """NAME.key and NAME.key_secret in `folder` (made if needed); refuses to overwrite."""
    if not re.fullmatch(r"[A-Za-z0-9_.-]{1,64}", name) or name.startswith("."):
        raise InputError(f"key name {name!r}: use letters, digits, '.', '_' or '-'")
    d = Path(folder).expanduser()
    d.mkdir(parents=True, exist_ok=True)
    for suffix in (".key", ".key_secret"):
        if (d / f"{name}{suffix}").exists():
            raise InputError(f"{d / (name + suffix)} exists; choose another name or remove it")
    public, secret = zmq.auth.create_certificates(d, name)
    Path(secret).chmod(0o600)
    return Path(public), Path(secret)
