"""`aoctl serve` as a process: SIGTERM, the device lock, kill -9 during state writes, bad state,
CURVE, systemd's notify socket, and the client verbs."""

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import zmq

from aoctl.config import load_config
from aoctl.core.errors import InputError
from aoctl.daemon.client import DaemonClient, DaemonError, DaemonUnavailable
from aoctl.daemon.security import ServerSecurity, generate_keys, is_local
from aoctl.daemon.settings import DaemonSettings
from aoctl.daemon.state import STATE_VERSION, StateStore

from .daemon_rig import log_of, start_process, wait_ready, write_config
from .hv_rig import wait_until


def aoctl(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "aoctl", *args], capture_output=True, text=True, timeout=timeout)


def refused_serve(cfg) -> str:
    """`aoctl serve` that must be refused (exit 2): its last line on stderr."""
    second = aoctl("serve", "--config", str(cfg))
    assert second.returncode == 2
    return second.stderr.strip().splitlines()[-1]


def stop(p: subprocess.Popen) -> int:
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
    return p.wait(60)


@pytest.mark.slow
def test_sigterm_stops_cleanly_with_the_mirror_safe_and_a_second_daemon_is_refused(tmp_path):
    cfg = write_config(tmp_path)
    p = start_process(cfg)
    try:
        wait_ready(cfg, p)
        line = refused_serve(cfg)
        assert f"pid {p.pid}" in line and "serves this state directory" in line
        config = load_config(cfg)
        with DaemonClient(config.daemon) as c:
            job = c.request("interaction.measure")
            assert c.wait_job(job["job"])["state"] == "done"
            c.request("loop.start")
            assert wait_until(lambda: c.request("status")["loop"]["steps"] >= 5, 30.0)  # the loop drives the mirror
            assert np.max(np.abs(c.request("mirror.get")["applied_v"])) > 1.0
    finally:
        code = stop(p)
    assert code == 0, log_of(cfg)
    log = [json.loads(x) for x in (tmp_path / "mirror-commands.jsonl").read_text().splitlines()]
    assert np.allclose(log[-1]["volts"], 0.0) and "safe" in log[-1]["reason"]
    assert "mirror safe, devices closed" in log_of(cfg)
    # the state survives the restart: the interaction matrix is back without measuring
    p = start_process(cfg)
    try:
        wait_ready(cfg, p)
        with DaemonClient(config.daemon) as c:
            assert c.request("status")["loop"]["interaction_matrix"] is True
    finally:
        assert stop(p) == 0


@pytest.mark.slow  # six processes killed mid-write
def test_kill_9_during_state_writes_leaves_a_readable_state(tmp_path):
    """A child rewrites the state as fast as it can; killed at random moments, the state always loads."""
    code = (
        "import sys, numpy as np\n"
        "from aoctl.daemon.state import StateStore\n"
        "s = StateStore(sys.argv[1]).load()\n"
        "k = 0\n"
        "print('ready', flush=True)\n"
        "while True:\n"
        "    k += 1\n"
        "    s.set_reference(np.full(25, k * 1e-3), 'set')\n"
        "    s.set_matrices(np.full((40, 7), k), np.full((7, 40), k), k)\n"
    )
    rng = np.random.default_rng(3)
    for _ in range(6):
        child = subprocess.Popen([sys.executable, "-c", code, str(tmp_path)], stdout=subprocess.PIPE)
        assert child.stdout.readline().strip() == b"ready"
        time.sleep(float(rng.uniform(0.05, 0.4)))
        child.send_signal(signal.SIGKILL)
        child.wait()
        s = StateStore(tmp_path).load()
        k = s.state.reference.coefficients[0] / 1e-3
        assert k >= 1 and np.allclose(s.state.reference.coefficients, s.state.reference.coefficients[0])
        assert s.matrices is not None and np.all(s.matrices.interaction == s.matrices.interaction[0, 0])


@pytest.mark.slow
def test_kill_9_of_the_daemon_mid_writes_keeps_the_last_acknowledged_reference(tmp_path):
    cfg = write_config(tmp_path)
    config = load_config(cfg)
    p = start_process(cfg)
    acknowledged = [0]
    try:
        wait_ready(cfg, p)

        def hammer() -> None:
            with DaemonClient(config.daemon, timeout_s=2.0) as c:
                for k in range(1, 100000):
                    try:
                        c.request("reference.set", coefficients=[0, 0, 0, k * 1e-4])
                    except DaemonUnavailable:
                        return
                    acknowledged.append(k)

        t = threading.Thread(target=hammer)
        t.start()
        assert wait_until(lambda: len(acknowledged) >= 20, 60.0)  # state writes under way
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait()
    t.join(10)
    assert acknowledged[-1] > 10
    p = start_process(cfg)
    try:
        wait_ready(cfg, p)  # the lock died with the killed process
        with DaemonClient(config.daemon) as c:
            k = round(c.request("reference.get")["coefficients"][3] / 1e-4)
    finally:
        assert stop(p) == 0
    assert k in (acknowledged[-1], acknowledged[-1] + 1)  # the last acknowledged, or the one being written


@pytest.mark.slow  # seconds: the README's command stays under 3 min
def test_an_unreadable_state_stops_the_start_and_is_left_untouched(tmp_path):
    cfg = write_config(tmp_path)
    state = tmp_path / "state" / "state.json"
    state.parent.mkdir(parents=True)
    state.write_text('{"version": 1, "reference": {"time": 0, "coeff')
    line = refused_serve(cfg)
    assert "state.json" in line and "unreadable" in line
    assert state.read_text() == '{"version": 1, "reference": {"time": 0, "coeff'


@pytest.mark.parametrize("coefficient", ["NaN", "Infinity", "1e6", "1e400", '"0.01"', "true"])
def test_a_saved_reference_is_validated_like_a_request(tmp_path, coefficient):
    state = tmp_path / "state.json"
    coefficients = f"[0, 0, 0, {coefficient}]"
    text = '{"version": 1, "reference": {"time": 1, "coefficients": ' + coefficients + ', "source": "set"}}'
    state.write_text(text)
    with pytest.raises(InputError, match="invalid state"):
        StateStore(tmp_path).load()
    assert state.read_text() == text  # left as it was


def _calibration_record(**change) -> dict:
    record = {"time": 1.0, "job": "j", "run_dir": "r", "initial_strehl": 0.5, "strehl": [0.8, 0.9],
              "best_iteration": 2, "reference": [0.0, 0.01], "coefficients": [[0.0, 0.01], [0.0, 0.0]]}  # fmt: skip
    return record | change


@pytest.mark.parametrize(
    "change",
    [
        {"initial_strehl": "NaN"},
        {"strehl": [0.8, "Infinity"]},
        {"reference": ["NaN"]},
        {"coefficients": [["NaN"]]},
        {"best_iteration": 1.5},
        {"strehl": "0.9"},
    ],  # fmt: skip
)
def test_a_saved_calibration_record_is_validated_like_a_request(tmp_path, change):
    """A record with NaN (or a value of the wrong type) is refused at start, naming the file, and never served."""
    record = json.dumps(_calibration_record(**change)).replace('"NaN"', "NaN").replace('"Infinity"', "Infinity")
    text = '{"version": 1, "calibrations": [' + record + "]}"
    (tmp_path / "state.json").write_text(text)
    with pytest.raises(InputError, match=r"state.json: invalid state \(calibrations\.0\."):
        StateStore(tmp_path).load()
    assert (tmp_path / "state.json").read_text() == text
    (tmp_path / "state.json").write_text('{"version": 1, "calibrations": [' + json.dumps(_calibration_record()) + "]}")
    assert StateStore(tmp_path).load().state.calibrations[0].strehl == [0.8, 0.9]  # a good one is read


def test_a_state_file_of_the_previous_version_is_migrated_and_kept(tmp_path, caplog):
    """Version 1 (before calibration records kept the final Strehl's uncertainty) loads, says what changed,
    keeps the old file beside, and is written as the current version at the next change."""
    record = _calibration_record()
    record.pop("final_strehl_uncertainty", None)
    text = json.dumps({"version": 1, "calibrations": [record]})
    (tmp_path / "state.json").write_text(text)
    with caplog.at_level("WARNING", logger="aoctl.state"):
        store = StateStore(tmp_path).load()
    assert store.state.version == STATE_VERSION == 2 and store.state.calibrations[0].final_strehl_uncertainty is None
    assert "version 1 -> 2" in caplog.text and "final_strehl_uncertainty" in caplog.text
    assert (tmp_path / "state.json.v1").read_text() == text  # nothing the older aoctl saved is lost
    store.set_reference([0.0, 0.0, 0.0, 0.01], "set")
    saved = json.loads((tmp_path / "state.json").read_text())
    assert saved["version"] == 2 and saved["calibrations"][0]["final_strehl_uncertainty"] is None


@pytest.mark.parametrize(
    "version, says", [(3, "written by a newer aoctl"), ('"2"', "not a version"), (0, "not a version")]
)
def test_a_state_file_of_an_unknown_version_is_refused_and_left_alone(tmp_path, version, says):
    text = '{"version": ' + str(version) + ', "calibrations": []}'
    (tmp_path / "state.json").write_text(text)
    with pytest.raises(InputError, match=says):
        StateStore(tmp_path).load()
    assert (tmp_path / "state.json").read_text() == text and not list(tmp_path.glob("state.json.v*"))


@pytest.mark.parametrize("which", ["interaction", "noise"])
def test_saved_matrices_with_non_finite_values_are_refused(tmp_path, which):
    arrays = {"interaction": np.ones((6, 2)), "control": np.ones((2, 6)), "noise": np.ones((6, 2))}
    arrays[which][1, 1] = np.nan
    np.savez(tmp_path / "matrices.npz", modes_kept=2, time=1.0, **arrays)
    with pytest.raises(InputError, match=f"matrices.npz: the {which} matrix holds non-finite values"):
        StateStore(tmp_path).load()


@pytest.mark.slow
def test_two_daemons_with_different_endpoints_cannot_share_a_state_directory(tmp_path):
    cfg = write_config(tmp_path / "a")
    other = tmp_path / "b" / "config.toml"
    other.parent.mkdir()
    text = cfg.read_text().replace(str(tmp_path / "a") + "/command.sock", str(tmp_path / "b") + "/command.sock")
    other.write_text(text.replace(str(tmp_path / "a") + "/telemetry.sock", str(tmp_path / "b") + "/telemetry.sock"))
    assert load_config(other).daemon.state_dir == load_config(cfg).daemon.state_dir
    p = start_process(cfg)
    try:
        wait_ready(cfg, p)
        line = refused_serve(other)
        assert f"pid {p.pid}" in line and "serves this state directory" in line
    finally:
        assert stop(p) == 0


@pytest.mark.slow
def test_client_verbs_and_a_missing_daemon(tmp_path):
    cfg = write_config(tmp_path)
    r = aoctl("status", "--config", str(cfg), "--timeout", "0.5")
    assert r.returncode == 2 and "aoctl serve" in r.stderr  # within the timeout: no daemon yet
    r = aoctl("status", "--config", str(cfg), "--timeout", "600")  # a refused connection is not waited out
    endpoint = load_config(cfg).daemon.command_endpoint
    assert r.returncode == 2 and f"no daemon is listening at {endpoint} (connection refused)" in r.stderr
    assert "start one with `aoctl serve`" in r.stderr
    p = start_process(cfg)
    try:
        wait_ready(cfg, p)
        r = aoctl("status", "--config", str(cfg))
        assert r.returncode == 0 and json.loads(r.stdout)["daemon"]["pid"] == p.pid
        r = aoctl("loop", "start", "--config", str(cfg))
        assert r.returncode == 2 and "not_ready" in r.stderr
        r = aoctl("send", "control.take", "--config", str(cfg))
        assert r.returncode == 2 and "stays connected" in r.stderr
        assert aoctl("send", "loop.stop", "--config", str(cfg)).returncode == 0  # nobody was locked out
        r = aoctl("send", "interaction.measure", "--wait", "--config", str(cfg))
        assert r.returncode == 0 and json.loads(r.stdout)["state"] == "done"
        r = aoctl("send", "reference.set", "coefficients=[0,0,0,0.01]", "note=cli", "--config", str(cfg))
        assert r.returncode == 0 and json.loads(r.stdout)["note"] == "cli"
        r = aoctl("calibrate", "--daemon", "--iterations", "1", "--json", "--config", str(cfg))
        assert r.returncode == 0, r.stderr
        result = json.loads(r.stdout)
        assert len(result["iterations"]) == 1 and "true_strehl" in result["iterations"][0]
        r = aoctl("history", "--json", "--config", str(cfg))
        assert json.loads(r.stdout)["runs"][0]["run_dir"] == result["run_dir"]
        r = aoctl("history", "--config", str(cfg))  # a table with local times
        assert r.returncode == 0 and result["run_dir"] in r.stdout and r.stdout.startswith("time")
        r = aoctl("history", "--reference", "--config", str(cfg))  # "back" numbers what reference.restore takes
        assert r.returncode == 0 and r.stdout.startswith("back") and "calibration" in r.stdout
        assert time.strftime("%Y-%m-%d") in r.stdout
        r = aoctl("loop", "start", "--config", str(cfg))
        assert r.returncode == 0
        r = aoctl("watch", "--count", "2", "--json", "--config", str(cfg), "loop", timeout=60)
        assert r.returncode == 0 and [json.loads(x)["topic"] for x in r.stdout.splitlines()] == ["loop", "loop"]
        # frames on: readable lines by default, and --json carries a frame's shape, not its pixels
        assert aoctl("send", "telemetry.frames", "wfs_every=2", "--config", str(cfg)).returncode == 0
        r = aoctl("watch", "--count", "2", "--config", str(cfg), "frame", timeout=60)
        assert r.returncode == 0, r.stderr
        assert all(" frame " in x and "binned 4" in x for x in r.stdout.splitlines())
        r = aoctl("watch", "--count", "1", "--json", "--config", str(cfg), "frame", timeout=60)
        assert r.returncode == 0 and json.loads(r.stdout)["pixels"]["dtype"] == "uint32"
        # a reader that goes away early is not an error
        r = subprocess.run(f"{sys.executable} -m aoctl status --config {cfg} | head -c 10", shell=True,
                           capture_output=True, text=True, timeout=120)  # fmt: skip
        assert r.returncode == 0 and "error" not in r.stderr, r.stderr
    finally:
        assert stop(p) == 0


@pytest.mark.slow
def test_systemd_notify_ready_watchdog_and_stopping(tmp_path):
    cfg = write_config(tmp_path)
    address = str(tmp_path / "notify.sock")
    sink = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sink.bind(address)
    sink.settimeout(120)
    p = start_process(cfg, env={"NOTIFY_SOCKET": address, "WATCHDOG_USEC": "400000", "JOURNAL_STREAM": "1:1"})
    got = []
    try:
        while not any("READY=1" in g for g in got):
            got.append(sink.recv(4096).decode())
        sink.settimeout(5)
        got.append(sink.recv(4096).decode())  # pings every 0.2 s
        got.append(sink.recv(4096).decode())
    finally:
        assert stop(p) == 0
    try:
        while True:
            got.append(sink.recv(4096).decode())
    except TimeoutError:
        pass
    sink.close()
    assert sum("WATCHDOG=1" in g for g in got) >= 2
    assert any("STOPPING=1" in g for g in got)
    log = log_of(cfg)
    assert "<6>aoctl.serve: ready" in log  # journal priority prefixes


@pytest.mark.slow
def test_curve_admits_only_authorised_clients(tmp_path):
    keys = tmp_path / "keys"
    generate_keys(keys, "daemon")
    generate_keys(keys / "clients", "console")
    generate_keys(tmp_path / "other", "stranger")
    with pytest.raises(InputError, match="exists"):
        generate_keys(keys, "daemon")
    assert oct((keys / "daemon.key_secret").stat().st_mode & 0o777) == "0o600"
    port = _free_port()
    extra = (
        f'[daemon.curve]\nenabled = true\nserver_secret_key = "{keys}/daemon.key_secret"\n'
        f'authorized_clients = "{keys}/clients"\n'
    )
    cfg = write_config(tmp_path, extra, command_endpoint=f"tcp://127.0.0.1:{port}")
    config = load_config(cfg)
    assert config.daemon.curve.enabled and config.daemon.command_endpoint.startswith("tcp://")
    p = start_process(cfg)
    try:
        base = config.daemon
        console = base.model_copy(
            update={
                "client_secret_key": str(keys / "clients/console.key_secret"),
                "server_public_key": str(keys / "daemon.key"),
            }
        )
        deadline = time.monotonic() + 120
        while True:
            try:
                with DaemonClient(console, timeout_s=0.5) as c:
                    assert c.request("status")["control"]["you"].startswith("curve:")
                break
            except DaemonUnavailable:
                assert time.monotonic() < deadline and p.poll() is None, log_of(cfg)
        stranger = console.model_copy(update={"client_secret_key": str(tmp_path / "other/stranger.key_secret")})
        for who in (stranger, base):  # an unknown key, and no encryption at all
            with DaemonClient(who, timeout_s=1.0) as c, pytest.raises(DaemonUnavailable):
                c.request("status")
        # revoked: the key file removed while the console is connected; no restart
        with DaemonClient(console, timeout_s=10.0) as open_connection:
            open_connection.request("status")
            (keys / "clients/console.key").rename(tmp_path / "console.key.revoked")
            assert wait_until(lambda: _refused(open_connection), 60.0)  # checked every second
            with DaemonClient(console, timeout_s=1.0) as c, pytest.raises(DaemonUnavailable):
                c.request("status")  # a new connection is refused at the handshake
        # given back and SIGHUP: admitted again
        (tmp_path / "console.key.revoked").rename(keys / "clients/console.key")
        p.send_signal(signal.SIGHUP)
        assert wait_until(lambda: _admitted(console), 60.0)
        assert p.poll() is None and "SIGHUP: reading authorized_clients again" in log_of(cfg)
    finally:
        assert stop(p) == 0


def _refused(c: DaemonClient) -> bool:
    try:
        c.request("status")
    except DaemonError as e:
        return "not_authorized" in str(e)
    return False


def _admitted(config: DaemonSettings) -> bool:
    try:
        with DaemonClient(config, timeout_s=1.0) as c:
            return c.request("status")["control"]["you"].startswith("curve:")
    except DaemonUnavailable:
        return False


def test_binding_beyond_loopback_needs_curve():
    assert is_local("tcp://127.0.0.1:5555") and is_local("ipc:///tmp/x") and is_local("tcp://[::1]:5")
    assert not is_local("tcp://0.0.0.0:5555") and not is_local("tcp://*:5555") and not is_local("tcp://lab-pc:1")
    with pytest.raises(InputError, match="not a loopback"):
        ServerSecurity(zmq.Context.instance(), DaemonSettings(), ["tcp://0.0.0.0:5555"])
    ServerSecurity(zmq.Context.instance(), DaemonSettings(insecure_remote=True), ["tcp://0.0.0.0:5555"]).stop()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


if os.name != "posix":  # pragma: no cover
    pytest.skip("POSIX signals and sockets", allow_module_level=True)


HUNG_SUBSCRIBER = """
import os, signal, sys
from aoctl.config import load_config
from aoctl.daemon.client import subscribe
frames = (m for t, m in subscribe(load_config(sys.argv[1]).daemon, [""], timeout_s=30) if t == "frame")
first = next(frames)
print("ready", first["seq"], *first["shape"], flush=True)
os.kill(os.getpid(), signal.SIGSTOP)  # hangs, subscribed, while the daemon keeps publishing
print(first["seq"], *[next(frames)["seq"] for _ in range(5)], flush=True)
"""


def rss_mb(pid: int) -> float:
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS")


@pytest.mark.slow
def test_a_hung_subscriber_to_full_frames_costs_bounded_memory_and_sees_its_losses(tmp_path):
    cfg = write_config(tmp_path)
    p = start_process(cfg)
    sub = None
    try:
        wait_ready(cfg, p)
        config = load_config(cfg)
        with DaemonClient(config.daemon) as c:
            assert c.wait_job(c.request("interaction.measure")["job"])["state"] == "done"
            c.request("loop.start")
            c.request("telemetry.frames", wfs_every=1, binning=1)  # every frame, unbinned
            sub = subprocess.Popen([sys.executable, "-c", HUNG_SUBSCRIBER, str(cfg)], stdout=subprocess.PIPE, text=True)
            ready = sub.stdout.readline().split()
            assert ready[0] == "ready"
            frame_mb = int(ready[2]) * int(ready[3]) * 4 / 2**20

            def steps_now() -> int:
                return c.request("status")["loop"]["steps"]

            start = steps_now()
            assert wait_until(lambda: steps_now() > start + 20, 60.0)  # the subscriber's queue is full by now
            before = rss_mb(p.pid)
            steps_before = steps_now()
            # enough frames that keeping them all for the hung subscriber would grow the daemon by 300 MB
            assert wait_until(lambda: (steps_now() - steps_before) * frame_mb > 300, 120.0)
            grown = rss_mb(p.pid) - before
            steps = steps_now() - steps_before
            # kept for the hung subscriber, every frame would be steps x frame_mb
            assert steps * frame_mb > 200, (steps, frame_mb)
            assert grown < 100, f"the daemon grew by {grown:.0f} MB while {steps} frames of {frame_mb:.1f} MB went out"
            sub.send_signal(signal.SIGCONT)
            seqs = [int(x) for x in sub.stdout.readline().split()]
            assert len(seqs) == 6 and max(np.diff(seqs)) > 1  # the subscriber sees its loss as a gap in seq
    finally:
        if sub is not None:
            sub.kill()
        assert stop(p) == 0


def test_the_interaction_matrix_noise_is_saved_beside_it_and_older_files_still_load(tmp_path):
    s = StateStore(tmp_path).load()
    noise = np.random.default_rng(0).normal(size=(40, 7))
    s.set_matrices(np.ones((40, 7)), np.ones((7, 40)), 5, noise)
    assert np.array_equal(StateStore(tmp_path).load().matrices.noise, noise)
    s.set_matrices(np.ones((40, 7)), np.ones((7, 40)), 5)  # as an older aoctl wrote it: no noise
    assert StateStore(tmp_path).load().matrices.noise is None
    with np.load(tmp_path / "matrices.npz") as z:
        bad = {k: z[k] for k in z.files}
    np.savez(tmp_path / "matrices.npz", **bad, noise=np.ones((3, 3)))
    with pytest.raises(InputError, match="noise matrix"):
        StateStore(tmp_path).load()
