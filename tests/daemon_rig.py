"""A daemon on the simulated bench for tests: its config file, in a thread or as a process, and clients."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import zmq

from aoctl.config import load_config
from aoctl.daemon.client import DaemonClient, DaemonUnavailable

FAST_BENCH = """
[wfs]
pitch_um = 272.0
[sim.wfs]
photons = 1.2e6
samples_per_lenslet = 16
[sim.aberrations]
drift_rms_waves = 0.0
[loop]
gain = 0.6
max_steps = 15
[mirror]
command_log = "{dir}/mirror-commands.jsonl"
[mirror.safety]
step_interval_s = 0.0
[calibration]
iterations = 1
frames_per_plane = 1
run_root = "{dir}/runs"
[daemon]
command_endpoint = "{command}"
telemetry_endpoint = "ipc://{dir}/telemetry.sock"
frame_endpoint = "ipc://{dir}/frames.sock"
state_dir = "{dir}/state"
telemetry_rate_hz = 20.0
{extra}
"""


def write_config(folder: Path, extra: str = "", command_endpoint: str | None = None) -> Path:
    """config.toml in `folder` for a fast simulated bench; `extra` is appended inside [daemon]."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "config.toml"
    command = command_endpoint or f"ipc://{folder}/command.sock"
    path.write_text(FAST_BENCH.format(dir=folder, extra=extra, command=command))
    return path


class CheckedClient(DaemonClient):
    """A client that checks every result against its published model (aoctl.daemon.results)."""

    def request(self, cmd: str, timeout_s: float | None = None, **arguments) -> dict:
        from aoctl.daemon.results import check_result

        result = super().request(cmd, timeout_s, **arguments)
        check_result(cmd, result)
        return result


class ThreadDaemon:
    """serve() in a thread of this process, so tests can reach the bench (faults, truth)."""

    def __init__(self, config_path: Path) -> None:
        from aoctl.daemon.serve import serve

        self.config = load_config(config_path)
        self.server = None
        self.error: BaseException | None = None
        ready = threading.Event()

        def on_ready(server, telemetry) -> None:
            self.server = server
            ready.set()

        def run() -> None:
            try:
                serve(self.config, on_ready=on_ready)
            except BaseException as e:  # noqa: BLE001 - reported to the test
                self.error = e
                ready.set()

        self.thread = threading.Thread(target=run, daemon=True)
        self.thread.start()
        if not ready.wait(120) or self.error is not None:
            raise RuntimeError(f"daemon did not start: {self.error!r}")

    @property
    def system(self):
        return self.server.system

    @property
    def bench(self):
        return self.server.system.devices.bench

    def client(self, timeout_s: float = 10.0) -> DaemonClient:
        return CheckedClient(self.config.daemon, timeout_s=timeout_s)

    def stop(self) -> None:
        if self.thread.is_alive():
            with self.client() as c:
                c.request("shutdown")
            self.thread.join(60)


def start_process(config_path: Path, *extra_args: str, env: dict | None = None) -> subprocess.Popen:
    """`aoctl serve` as a child process (stderr to a log file beside the config)."""
    log = (config_path.parent / "serve.log").open("ab")
    return subprocess.Popen(
        [sys.executable, "-m", "aoctl", "serve", "--config", str(config_path), *extra_args],
        stdout=log,
        stderr=log,
        env={**os.environ, **(env or {})},
    )


def wait_ready(config_path: Path, process: subprocess.Popen | None = None, timeout_s: float = 120.0) -> None:
    config = load_config(config_path)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if process is not None and process.poll() is not None:
            raise RuntimeError(f"daemon exited with {process.returncode}: {log_of(config_path)}")
        try:
            with DaemonClient(config.daemon, timeout_s=0.5) as c:
                c.request("status")
                return
        except DaemonUnavailable:
            time.sleep(0.2)
    raise RuntimeError(f"daemon not ready: {log_of(config_path)}")


def log_of(config_path: Path) -> str:
    p = config_path.parent / "serve.log"
    return p.read_text()[-3000:] if p.exists() else ""


def raw_exchange(endpoint: str, frames: list[bytes], timeout_s: float = 2.0) -> list[bytes] | None:
    """Send frames from a fresh DEALER; the reply frames, or None when none comes."""
    context = zmq.Context.instance()
    s = context.socket(zmq.DEALER)
    s.setsockopt(zmq.LINGER, 0)
    s.connect(endpoint)
    try:
        s.send_multipart(frames)
        if not s.poll(timeout_s * 1e3):
            return None
        return s.recv_multipart()
    finally:
        s.close(linger=0)


def request_doc(cmd: str, **arguments) -> bytes:
    return json.dumps({"id": uuid.uuid4().hex[:8], "cmd": cmd, **arguments}).encode()


class Listener:
    """Telemetry collected on a thread: `messages` fills until `count` arrive, a message satisfies `until`,
    or `timeout_s` passes without one of the topics asked for.

    Returns once the subscription is live: the daemon's heartbeat (1 Hz, subscribed to as well) or
    any message asked for has come through it, so nothing published after the constructor is missed.
    """

    def __init__(self, config, topics: list[str], count: int | None = None, timeout_s: float = 3.0, until=None) -> None:
        from aoctl.daemon.client import subscribe

        self.messages: list[dict] = []
        self.live = threading.Event()
        wanted = set(topics)

        def asked_for(topic: str) -> bool:
            return "" in wanted or topic in wanted

        def listen() -> None:
            last = time.monotonic()
            for topic, m in subscribe(config.daemon, [*topics, "heartbeat"], timeout_s=timeout_s):
                self.live.set()
                if not asked_for(topic):
                    if time.monotonic() - last > timeout_s:
                        return
                    continue
                last = time.monotonic()
                self.messages.append(m)
                if (count is not None and len(self.messages) >= count) or (until is not None and until(m)):
                    return

        self.thread = threading.Thread(target=listen)
        self.thread.start()
        if not self.live.wait(10.0):
            raise RuntimeError("no telemetry within 10 s: is the daemon publishing its heartbeat?")

    def join(self, timeout_s: float = 30.0) -> list[dict]:
        self.thread.join(timeout_s)
        return self.messages


def free_udp_tcp_port() -> int:
    """A loopback port free for TCP and UDP both (Channel Access uses the two on one number)."""
    while True:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as t:
            t.bind(("127.0.0.1", 0))
            port = t.getsockname()[1]
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as u:
            try:
                u.bind(("127.0.0.1", port))
            except OSError:
                continue
        return port


def channel_access_env(port: int) -> dict[str, str]:
    """EPICS variables for a Channel Access server and client on loopback and `port` alone (no broadcast)."""
    return {
        "EPICS_CA_SERVER_PORT": str(port),
        "EPICS_CAS_INTF_ADDR_LIST": "127.0.0.1",
        "EPICS_CAS_BEACON_ADDR_LIST": "127.0.0.1",
        "EPICS_CAS_AUTO_BEACON_ADDR_LIST": "NO",
        "EPICS_CA_ADDR_LIST": "127.0.0.1",
        "EPICS_CA_AUTO_ADDR_LIST": "NO",
    }
