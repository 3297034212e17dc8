"""The daemon on real ZeroMQ sockets and the simulated bench: commands, jobs, control, telemetry, fuzz, faults."""

import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zmq

from aoctl.daemon import messages, schema
from aoctl.daemon.client import DaemonError
from aoctl.daemon.topics import TOPIC_MODELS
from tests.hv_rig import wait_until

from .daemon_rig import Listener, ThreadDaemon, raw_exchange, request_doc, write_config


@pytest.fixture(scope="module")
def running_daemon(tmp_path_factory):
    d = ThreadDaemon(write_config(tmp_path_factory.mktemp("daemon")))
    with d.client() as c:
        job = c.request("interaction.measure")
        assert c.wait_job(job["job"])["state"] == "done"
    yield d
    d.stop()
    assert not d.thread.is_alive() and d.error is None


@pytest.fixture
def daemon(running_daemon):
    """The module's daemon, put back after each test whatever it did: no job, no faults armed, no
    control held, the loop stopped at the configured gain, the reference reset, no frames published."""
    d = running_daemon
    yield d
    s = d.system
    job = s.jobs.running()
    if job is not None:
        job.cancel_requested.set()
        assert wait_until(lambda: s.jobs.running() is None, 60.0), f"job {job.id} did not end"
    f = d.bench.faults
    f.camera_timeouts.clear()
    f.saturate.clear()
    f.unplugged.clear()
    f.mirror_naks_after = f.mirror_disconnect_after = None
    d.server.holder = None
    s.runner.thaw("test clean-up")
    s.runner.switch_off()
    s.loop_commands.frames(0, 4)
    s.loop.set_gain(d.config.loop.gain, d.config.loop.leak)
    s.reference.set([], "reset", "test clean-up")


def test_every_command_has_a_handler_and_a_model(daemon):
    from aoctl.daemon.jobs import JobInfo
    from aoctl.daemon.results import JOB_RESULTS, RESULTS

    assert set(daemon.server._handlers) == set(messages.COMMANDS) == set(RESULTS)
    jobs = {cmd for cmd, model in RESULTS.items() if model is JobInfo and cmd != "job.cancel"}
    assert jobs == set(JOB_RESULTS)  # every job's own result has its model too
    assert messages.CONTROLLING <= set(messages.COMMANDS)


def test_a_plain_req_client_gets_the_envelope_back(daemon):
    s = zmq.Context.instance().socket(zmq.REQ)
    s.setsockopt(zmq.LINGER, 0)
    s.connect(daemon.config.daemon.command_endpoint)
    s.send(json.dumps({"id": "req-1", "cmd": "status", "schema": 1}).encode())
    assert s.poll(5000)
    reply = json.loads(s.recv())
    s.close()
    assert reply["id"] == "req-1" and reply["ok"] is True
    status = reply["result"]
    assert status["daemon"]["schema"] == messages.SCHEMA_VERSION
    assert status["loop"]["interaction_matrix"] is True and status["mirror"]["electrodes"] == 49
    assert status["mirror"]["state"] == "known" and status["simulated"] == ["mirror", "wfs_camera", "focal_camera"]


def test_loop_closes_and_publishes_statistics(daemon):
    with daemon.client() as c:
        listener = Listener(daemon.config, ["loop"], count=10)
        c.request("loop.start")
        received = listener.join(20)
        status = c.request("status")
        c.request("loop.stop")
    assert status["loop"]["running"] and status["loop"]["residual_rms_px"] < 0.1
    assert len(received) >= 10 and all(m["topic"] == "loop" for m in received)
    steps = [m["steps"] for m in received]
    assert steps == sorted(steps) and steps[-1] > steps[0]


def test_frames_a_camera_driver_lost_are_a_warning_event_and_in_status(daemon):
    """The simulated camera never loses a frame; here its driver reports what a GigE Vision driver counts
    (dropped: gaps in the camera's frame ids, incomplete: frames refused)."""
    camera = daemon.system.devices.wfs_camera
    counts = {"dropped": 0, "incomplete": 0}
    own_status = camera.status
    camera.status = lambda: {**own_status(), **counts}
    try:
        with daemon.client() as c:
            lost = Listener(daemon.config, ["event"], timeout_s=20.0, until=lambda m: "frames dropped" in m["message"])
            c.request("loop.start")
            assert wait_until(lambda: c.request("status")["loop"]["steps"] > 5, 20)
            counts.update(dropped=3, incomplete=1)
            event = lost.join(20)[-1]
            status = c.request("status")
            c.request("loop.stop")
        assert event["level"] == "warning" and event["camera"] == "wfs"
        assert "3 frames dropped, 1 incomplete" in event["message"]
        assert status["cameras"]["wfs"]["dropped"] == 3 and status["cameras"]["wfs"]["incomplete"] == 1
        assert status["cameras"]["focal"]["dropped"] is None  # the simulated camera does not count them
    finally:
        del camera.status


def test_reference_is_saved_before_the_reply_and_has_a_history(daemon):
    state_file = daemon.system.state.state_file
    with daemon.client() as c:
        c.request("reference.set", coefficients=[0, 0, 0, 0.02, 0.01], note="test")
        saved = json.loads(state_file.read_text())["reference"]
        assert saved["coefficients"][3:5] == [0.02, 0.01] and saved["note"] == "test"
        assert np.allclose(daemon.system.loop.reference[3:5], [0.02, 0.01])
        with pytest.raises(DaemonError, match="out_of_range"):
            c.request("reference.set", coefficients=[0.0] * 100)  # more than this daemon's 45 modes
        with pytest.raises(DaemonError, match="bad_request"):
            c.request("reference.set", coefficients=[0.0] * 300)  # more than any daemon's
        with pytest.raises(DaemonError, match="bad_request"):
            c.request("reference.set", coefficients=[0, "x"])
        with pytest.raises(DaemonError, match="out_of_range.*centroid window"):
            c.request("reference.set", coefficients=[0] * 10 + [2.0])  # spots beyond the WFS's windows
        assert json.loads(state_file.read_text())["reference"]["note"] == "test"  # nothing saved
        c.request("reference.reset")
        history = c.request("reference.history", limit=5)["history"]
        you = c.request("status")["control"]["you"]
        assert [h["source"] for h in history[:2]] == ["reset", "set"] and history[0]["client"] == you
        assert np.allclose(daemon.system.loop.reference, 0.0)
        restored = c.request("reference.restore", back=1)  # the "set" above, back on the loop
        assert restored["source"] == "restore" and restored["restored_from"] == history[1]["time"]
        assert np.allclose(daemon.system.loop.reference[3:5], [0.02, 0.01])
        assert json.loads(state_file.read_text())["reference"]["restored_from"] == history[1]["time"]
        with pytest.raises(DaemonError, match="not_found"):
            c.request("reference.restore", back=1000)
        with pytest.raises(DaemonError, match="bad_request"):
            c.request("reference.restore", back=0)


@pytest.mark.slow  # seconds: the README's command stays under 3 min
def test_a_shot_freezes_the_mirror_for_its_window_then_the_loop_resumes(daemon):
    mirror, runner = daemon.system.devices.mirror, daemon.system.runner
    with daemon.client() as c:
        c.request("loop.start")
        assert wait_until(lambda: c.request("status")["loop"]["steps"] >= 3, 30.0)
        record = c.request("shot.freeze", shot_id="S-0042", window_s=1.5)
        assert record["loop_running"] and record["applied_v"] is not None and record["ended"] is None
        writes, steps = mirror.writes, c.request("status")["loop"]["steps"]
        status = c.request("status")
        assert status["shot"]["id"] == "S-0042" and 0 < status["shot"]["remaining_s"] <= 1.5
        for cmd, arguments in (
            ("loop.start", {}),
            ("calibrate", {"iterations": 1}),
            ("mirror.flat", {}),
            ("reference.set", {"coefficients": [0, 0, 0, 0.01]}),
            ("loop.gain", {"gain": 0.3}),
        ):
            with pytest.raises(DaemonError, match="busy: the mirror is frozen for shot S-0042"):
                c.request(cmd, **arguments)  # fmt: skip
        with pytest.raises(DaemonError, match="already frozen"):
            c.request("shot.freeze", shot_id="S-0043", window_s=1.0)
        assert mirror.writes == writes  # nothing moved the mirror while frozen
        assert wait_until(lambda: c.request("status")["shot"] is None, 30.0)  # the window ended
        assert wait_until(lambda: c.request("status")["loop"]["steps"] > steps, 30.0)  # the loop runs again
        assert steps <= c.request("status")["loop"]["steps"] and c.request("status")["loop"]["running"]
        saved = json.loads(daemon.system.state.state_file.read_text())["shots"][0]
        assert saved["id"] == "S-0042" and saved["ended_by"] == "its window ended"
        assert saved["applied_v"] == record["applied_v"]
        # released early; and the emergency stop ends a freeze too
        c.request("shot.freeze", shot_id="S-0044", window_s=60.0)
        assert c.request("shot.release")["shot"] == "S-0044"
        assert wait_until(lambda: runner.running, 10.0)
        with pytest.raises(DaemonError, match="not_found"):
            c.request("shot.release")
        c.request("shot.freeze", shot_id="S-0045", window_s=60.0)
        c.request("mirror.safe")
        assert c.request("status")["shot"] is None and not runner.running  # safe: the loop stays open
        assert json.loads(daemon.system.state.state_file.read_text())["shots"][0]["ended_by"] == "mirror.safe"


def test_a_shot_is_refused_while_a_job_would_be_corrupted_by_it(daemon):
    with daemon.client() as c:
        started = Listener(daemon.config, ["calibration"], timeout_s=30.0, until=lambda m: m["state"] == "started")
        job = c.request("calibrate", iterations=3)
        assert started.join(60)
        with pytest.raises(DaemonError, match="a shot now would corrupt what it measures"):
            c.request("shot.freeze", shot_id="S-1", window_s=1.0)
        c.request("job.cancel", job=job["job"])
        assert c.wait_job(job["job"])["state"] == "cancelled"
    assert daemon.system.runner.shot is None


def test_nan_in_a_request_is_refused(daemon):
    reply = raw_exchange(daemon.config.daemon.command_endpoint, [b"", b'{"id":"n","cmd":"loop.gain","gain":NaN}'])
    assert json.loads(reply[-1])["error"]["code"] == "bad_request"
    reply = raw_exchange(
        daemon.config.daemon.command_endpoint, [b"", b'{"id":"n","cmd":"reference.set","coefficients":[Infinity]}']
    )
    assert json.loads(reply[-1])["error"]["code"] == "bad_request"
    assert daemon.system.loop.config.gain == 0.6


def test_one_client_controls_others_read(daemon):
    with daemon.client() as a, daemon.client() as b:
        assert a.request("control.take")["holder"].startswith("conn#")
        with pytest.raises(DaemonError, match="not_controller"):
            b.request("loop.gain", gain=0.3)
        with pytest.raises(DaemonError, match="not_controller"):
            b.request("control.take")
        assert b.request("status")["control"]["holder"] == a.request("status")["control"]["you"]
        b.request("mirror.get")  # reading is allowed
        a.request("loop.gain", gain=0.6)
        b.request("control.take", force=True)
        with pytest.raises(DaemonError, match="not_controller"):
            a.request("loop.gain", gain=0.5)
        b.request("control.release")
        a.request("loop.gain", gain=0.6)


def test_status_never_waits_for_a_job_and_device_commands_are_busy(daemon):
    with daemon.client() as c:
        before = daemon.system.loop.reference.copy()
        started = Listener(daemon.config, ["calibration"], timeout_s=30.0, until=lambda m: m["state"] == "started")
        job = c.request("calibrate", iterations=3)
        assert started.join(60) and started.messages[-1]["job"] == job["job"]  # the job holds the devices
        status = c.request("status")
        assert status["job"]["job"] == job["job"]  # status names the running job: answered while it works
        with pytest.raises(DaemonError, match="busy"):
            c.request("mirror.flat")
        with pytest.raises(DaemonError, match="busy"):
            c.request("interaction.measure")
        c.request("job.cancel", job=job["job"])
        info = c.wait_job(job["job"])
    assert info["state"] == "cancelled"
    assert np.allclose(daemon.system.loop.reference, before)


@pytest.mark.slow
def test_calibration_job_keeps_the_best_reference_and_its_history(daemon):
    def loop_stopped(m: dict) -> bool:  # the test's last action below
        return m["topic"] == "event" and m["kind"] == "loop" and m["message"] == "stopped"

    # quiet gaps of seconds are normal during a calibration on a busy machine: stop at the end instead
    listener = Listener(daemon.config, [""], timeout_s=60.0, until=loop_stopped)
    with daemon.client() as c:
        events = []
        c.request("loop.start")
        job = c.request("calibrate", iterations=2)
        info = c.wait_job(job["job"], on_progress=events.append)
        c.request("loop.stop")
        assert info["state"] == "done", info["error"]
        result = info["result"]
        assert [e["iteration"] for e in events] == [1, 2]
        assert len(result["iterations"]) == 2 and result["iterations"][0]["true_strehl"] > 0
        ref = c.request("reference.get")
        runs = c.request("calibration.history", limit=1)["runs"]
        strehl = c.request("status")["strehl"]
    # the one number: the reference left on the loop, measured afresh at the end (not the best of the noisy)
    assert strehl["estimate"] == result["final_strehl"]
    assert strehl["job"] == job["job"] and strehl["age_s"] >= 0 and strehl["run_dir"] == result["run_dir"]
    assert ref["source"] == "calibration" and np.allclose(ref["coefficients"], result["reference"])
    assert runs[0]["job"] == job["job"] and runs[0]["strehl"] == [r["strehl"] for r in result["iterations"]]
    published = listener.join(30)
    # every message follows its documented model (docs/schema/daemon.json)
    for m in published:
        TOPIC_MODELS[m["topic"]].model_validate(m)
    states = [m["state"] for m in published if m["topic"] == "calibration"]
    assert states == ["started", "iteration", "iteration", "done"]
    assert {m["topic"] for m in published} == {"heartbeat", "loop", "event", "calibration", "job"}


def test_the_published_schema_is_generated_from_the_models():
    committed = (Path(__file__).parents[1] / "docs" / "schema" / "daemon.json").read_text()
    assert committed == schema.render(), "run: python -m aoctl.daemon.schema docs/schema/daemon.json"


def test_fuzzed_command_socket_leaves_the_daemon_alive_and_the_mirror_untouched(daemon):
    endpoint = daemon.config.daemon.command_endpoint
    mirror = daemon.system.devices.mirror
    writes = mirror.writes
    rng = np.random.default_rng(7)
    good = json.loads(request_doc("loop.gain", gain=0.5))
    cases = [
        [b"", rng.bytes(int(rng.integers(0, 200)))],
        [b"", b"{" * 100000],  # deep nesting
        [b"", b"[1, 2, 3]"],
        [b"", b'{"id": 5, "cmd": "status"}'],
        [b"", b'{"id": "x", "cmd": "mirror.flat", "force": 1}'],
        [b"", b'{"id": "x", "cmd": "nonexistent"}'],
        [b"", json.dumps({**good, "gain": "high"}).encode()],
        [b"", json.dumps({**good, "gain": 7}).encode()],
        [b"", json.dumps({"id": "x" * 500, "cmd": "reference.set", "coefficients": [1e308] * 2}).encode()],
        [b"", b"a", b"b", b"c"],  # multipart garbage
        [rng.bytes(5), b"", b"", rng.bytes(10)],
        [b"", b"\xff\xfe\x00"],
        [b"", b'{"id":"x","cmd":"reference.set","coefficients":' + b"[0.1," * 10 + b"0]"],
    ]
    commands = sorted(messages.COMMANDS)
    keys = ["gain", "leak", "job", "coefficients", "force", "limit", "iterations", "diversity", "x"]
    values = [None, -1, 1e9, "s", [], {}, True, [1, [2]], "é" * 50]
    for _ in range(150):
        doc = {"id": str(rng.integers(1e6)), "cmd": commands[rng.integers(len(commands))]}
        doc[keys[rng.integers(len(keys))]] = values[rng.integers(len(values))]
        cases.append([b"", json.dumps(doc).encode()])
    refused = 0
    for frames in cases:
        cmd = ""
        try:
            cmd = json.loads(frames[-1]).get("cmd", "")
        except (ValueError, AttributeError):
            pass
        if cmd in ("shutdown", "mirror.flat", "mirror.safe", "loop.start", "calibrate", "interaction.measure"):
            continue  # valid versions of these legitimately act; the random arguments above are all invalid anyway
        reply = raw_exchange(endpoint, frames)
        assert reply is not None, frames
        doc = json.loads(reply[-1])
        refused += not doc["ok"]
    # larger than the socket's limit: libzmq drops the connection, no reply, daemon unharmed
    assert raw_exchange(endpoint, [b"", b" " * (5 * daemon.config.daemon.max_message_bytes)], 1.0) is None
    big = b'{"id":"big","cmd":"status","pad":"' + b"x" * 70000 + b'"}'
    reply = json.loads(raw_exchange(endpoint, [b"", big])[-1])
    assert reply["error"]["code"] == "too_large" and reply["id"] == "big"  # its id was readable: it comes back
    huge_int = b'{"id":"digits","cmd":"job.status","job":' + b"9" * 5000 + b"}"
    reply = json.loads(raw_exchange(endpoint, [b"", huge_int])[-1])
    assert reply["error"]["code"] == "bad_request" and reply["id"] == "digits" and "job" in reply["error"]["message"]
    with daemon.client() as c:
        assert c.request("status")["daemon"]["pid"] > 0
        c.request("control.take", force=True)  # a fuzz message may have taken control legitimately
        c.request("control.release")
        c.request("loop.gain", gain=0.6)
    assert refused > 100 and mirror.writes == writes


def test_concurrent_clients_each_get_their_own_replies(daemon):
    errors = []

    def worker(k: int) -> None:
        try:
            with daemon.client() as c:
                for i in range(30):
                    cmd = ("status", "mirror.get", "reference.get", "job.status")[(k + i) % 4]
                    doc = c.raw({"id": f"{k}-{i}", "cmd": cmd})
                    assert doc["id"] == f"{k}-{i}" and doc["ok"], doc
        except Exception as e:  # noqa: BLE001 - collected for the assertion
            errors.append(e)

    threads = [threading.Thread(target=worker, args=(k,)) for k in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert not errors


def test_camera_timeout_mid_calibration_restores_the_reference(daemon):
    with daemon.client() as c:
        c.request("reference.set", coefficients=[0, 0, 0, 0.01])
        before = daemon.system.loop.reference.copy()
        daemon.bench.faults.camera_timeout("focal", frames=50)  # only the calibration grabs focal frames
        job = c.request("calibrate", iterations=2)
        info = c.wait_job(job["job"])
        daemon.bench.faults.camera_timeouts.clear()
        assert info["state"] == "failed" and info["error"]["code"] == "device_error"
        assert np.allclose(daemon.system.loop.reference, before)
        assert c.request("reference.get")["coefficients"][3] == 0.01
        status = c.request("status")
        applied = np.array(c.request("mirror.get")["applied_v"])
        limits = daemon.system.devices.mirror.limits
        assert status["daemon"]["pid"] > 0
        assert applied.min() >= limits.min_v and applied.max() <= limits.max_v


def test_controller_nak_stops_the_loop_and_the_daemon_survives(daemon):
    faults = daemon.bench.faults
    with daemon.client() as c:
        faults.mirror_naks_after = daemon.system.devices.mirror.driver.commands + 3  # the loop's 3rd step on
        c.request("loop.start")
        assert wait_until(lambda: not c.request("status")["loop"]["running"], 30.0)  # stopped by the fault
        status = c.request("status")
        assert not status["loop"]["running"] and "DeviceFault" in status["fault"]
        with pytest.raises(DaemonError, match="device_error"):
            c.request("mirror.safe")  # the controller still refuses
        faults.mirror_naks_after = None
        c.request("mirror.safe")
        assert np.allclose(c.request("mirror.get")["applied_v"], 0.0)
        c.request("loop.start")
        assert c.request("status")["fault"] is None
        c.request("loop.stop")


def test_a_wfs_camera_lost_mid_loop_stops_it_holds_the_mirror_and_the_loop_closes_again_once_it_is_back(daemon):
    faults = daemon.bench.faults
    with daemon.client() as c:
        c.request("loop.start")
        assert wait_until(lambda: c.request("status")["loop"]["steps"] > 5, 20)
        faults.unplugged.add("wfs")
        assert wait_until(lambda: not c.request("status")["loop"]["running"], 30.0)  # stopped at once, no retries
        status = c.request("status")
        assert "DeviceDisconnected" in status["fault"] and "wfs camera is gone" in status["fault"]
        held = np.array(c.request("mirror.get")["applied_v"])
        assert np.abs(held).max() > 0  # the loop's last command, not the safe state
        time.sleep(0.5)
        assert np.array_equal(c.request("mirror.get")["applied_v"], held)  # held: nothing ramps or steps
        c.request("loop.start")  # the camera still gone: the first step stops the loop again
        assert wait_until(lambda: c.request("status")["fault"] is not None and
                          not c.request("status")["loop"]["running"], 30.0)  # fmt: skip
        assert np.array_equal(c.request("mirror.get")["applied_v"], held)
        faults.unplugged.discard("wfs")
        c.request("loop.start")
        steps = c.request("status")["loop"]["steps"]
        assert wait_until(lambda: c.request("status")["loop"]["steps"] > steps + 5, 20)
        status = c.request("status")
        c.request("loop.stop")
    assert status["fault"] is None and status["loop"]["running"] and status["loop"]["residual_rms_px"] < 0.1


@pytest.mark.slow  # a fresh daemon, its interaction matrix and a one-iteration calibration
def test_a_calibration_on_a_daemon_without_a_matrix_measures_one_first(tmp_path):
    d = ThreadDaemon(write_config(tmp_path))
    try:
        with d.client() as c:
            assert c.request("status")["loop"]["interaction_matrix"] is False
            job = c.request("calibrate", iterations=1)  # no not_ready: the job measures the matrix first
            messages = set()
            while (info := c.request("job.status", job=job["job"]))["state"] == "running":
                messages.add(info["message"])
                time.sleep(0.05)
            assert info["state"] == "done", info["error"]
            assert any(m.startswith("interaction matrix first: push-pull") for m in messages), messages
            assert len(info["events"]) == 1 and info["events"][0]["iteration"] == 1  # the iterations, as ever
            assert c.request("status")["loop"]["interaction_matrix"] is True
        assert d.system.state.matrices is not None  # saved, as interaction.measure saves it
    finally:
        d.stop()


@pytest.mark.slow  # a whole calibration job (9 s on an idle 2-core machine)
def test_controller_disconnect_mid_calibration_ends_the_job_and_the_daemon_lives(tmp_path):
    d = ThreadDaemon(write_config(tmp_path))
    try:
        with d.client() as c:
            assert c.wait_job(c.request("interaction.measure")["job"])["state"] == "done"
            c.request("reference.set", coefficients=[0, 0, 0, 0.01])
            before = d.system.loop.reference.copy()
            unknown = Listener(d.config, ["event"], timeout_s=20.0, until=lambda m: "state unknown" in m["message"])
            # the daemon is idle (loop off): only the calibration's loop steps command the mirror
            d.bench.faults.mirror_disconnect_after = d.system.devices.mirror.driver.commands + 10
            job = c.request("calibrate", iterations=2)
            info = c.wait_job(job["job"])
            assert info["state"] == "failed" and "DeviceDisconnected" in info["error"]["message"]
            status = c.request("status")
            assert "DeviceDisconnected" in status["fault"] and not status["loop"]["running"]
            # the controller could not be read back: the daemon says so, loudly
            assert status["mirror"]["state"] == "unknown" and "link lost" in status["mirror"]["unknown"]
            assert status["mirror"]["max_abs_v"] is None and c.request("mirror.get")["applied_v"] is None
            events = unknown.join()
            assert events and events[-1]["level"] == "error" and events[-1]["kind"] == "mirror"
            assert np.allclose(d.system.loop.reference, before)
            assert c.request("reference.get")["coefficients"][3] == 0.01  # the saved one is untouched
            with pytest.raises(DaemonError, match="device_error"):
                c.request("mirror.flat")
            assert c.request("job.status", job=job["job"])["state"] == "failed"
    finally:
        d.stop()
    assert not d.thread.is_alive() and d.error is None  # shut down cleanly although the mirror is gone


def test_wfs_frames_on_request_on_the_telemetry_socket(daemon):
    shape = daemon.system.devices.wfs_camera.sensor_shape
    listener = Listener(daemon.config, ["frame"], count=2, timeout_s=5.0)
    with daemon.client() as c:
        assert c.request("telemetry.frames", wfs_every=2, binning=8) == {"wfs_every": 2, "binning": 8}
        c.request("loop.start")
        got = listener.join(20)
        c.request("telemetry.frames", wfs_every=0)
        c.request("loop.stop")
    assert len(got) == 2
    for m in got:
        pixels = m.pop("pixels")
        TOPIC_MODELS["frame"].model_validate(m)
        assert pixels.shape == (shape[0] // 8, shape[1] // 8) and pixels.dtype == np.uint32
        assert pixels.max() > 4 * np.median(pixels)  # spots, binned
    assert got[1]["frame_number"] - got[0]["frame_number"] == 2


@pytest.mark.parametrize(
    "payload, where",
    [
        (b'{"id":"b1","cmd":"reference.set","coefficients":[0,true]}', "coefficients.1"),  # not a 1-wave tip
        (b'{"id":"b2","cmd":"loop.gain","gain":true}', "gain"),
        (b'{"id":"b3","cmd":"loop.gain","gain":"0.5"}', "gain"),
        (b'{"id":"b4","cmd":"loop.gain","gain":NaN}', "gain"),  # the id is readable: it comes back
        (b'{"id":"b5","cmd":"diversity.acquire","diversity":[1e9]}', "diversity.0"),
        (b'{"id":"b6","cmd":"diversity.acquire","diversity":[1e400]}', "diversity.0"),
        (b'{"id":"b7","cmd":"telemetry.frames","wfs_every":2.5}', "wfs_every"),
        (b'{"id":"b8","cmd":"control.take","force":1}', "force"),
    ],
)
def test_arguments_are_strictly_typed_finite_and_bounded(daemon, payload, where):
    gain, writes = daemon.system.loop.config.gain, daemon.system.devices.mirror.writes
    reply = json.loads(raw_exchange(daemon.config.daemon.command_endpoint, [b"", payload])[-1])
    assert reply["ok"] is False and reply["error"]["code"] == "bad_request"
    assert reply["id"] == json.loads(payload.replace(b"NaN", b"0"))["id"] and where in reply["error"]["message"]
    assert daemon.system.loop.config.gain == gain and daemon.system.devices.mirror.writes == writes
    assert daemon.system.jobs.running() is None


def test_schema_null_is_no_schema_and_true_is_not_one(daemon):
    ok = json.loads(
        raw_exchange(daemon.config.daemon.command_endpoint, [b"", b'{"id":"s","cmd":"status","schema":null}'])[-1]
    )
    assert ok["ok"] is True
    bad = json.loads(
        raw_exchange(daemon.config.daemon.command_endpoint, [b"", b'{"id":"t","cmd":"status","schema":true}'])[-1]
    )
    assert bad["error"]["code"] == "schema_version" and bad["id"] == "t"


def test_during_a_job_read_only_commands_answer_and_loop_settings_are_busy(daemon):
    with daemon.client() as c:
        c.request("wfs.slopes")  # a measurement exists
        gain = daemon.system.loop.config.gain
        job = c.request("calibrate", iterations=3)  # running (holding the devices) from this reply on
        for cmd, args in (("loop.gain", {"gain": 0.2}), ("loop.stop", {}), ("loop.start", {})):
            with pytest.raises(DaemonError, match="busy"):
                c.request(cmd, **args)
        assert len(c.request("wfs.slopes")["valid"]) > 0
        assert "coefficients" in c.request("wfs.wavefront")
        c.request("job.cancel", job=job["job"])
        assert c.wait_job(job["job"])["state"] == "cancelled"
    assert daemon.system.loop.config.gain == gain  # nothing sent mid-job persisted


def test_reference_get_always_has_the_loops_length(daemon):
    with daemon.client() as c:
        n = daemon.system.loop.modal.n_modes
        assert len(c.request("reference.get")["coefficients"]) == n
        c.request("reference.set", coefficients=[0, 0, 0, 0.01])
        assert len(c.request("reference.get")["coefficients"]) == n
        c.request("reference.reset")
        assert len(c.request("reference.get")["coefficients"]) == n


def test_loop_telemetry_keeps_its_configured_rate():
    from aoctl.daemon.loop_runner import next_slot

    period, slot, published = 0.1, 0.0, 0
    for step in range(1, 1001):  # loop steps every 15 ms: each publish is served a little late
        now = step * 0.015
        if now >= slot:
            slot = next_slot(slot, now, period)
            published += 1
    assert published == pytest.approx(15.0 / period, abs=2)  # 10 Hz over 15 s, not 1 / (0.1 + lateness)
    assert next_slot(0.0, 5.0, period) == pytest.approx(5.1)  # after a stall: no burst to catch up


def test_without_curve_no_client_can_learn_the_holders_routing_id_and_become_it(daemon):
    import zmq

    a = daemon.client()
    a.request("control.take")
    status = a.request("status")
    assert status["control"]["you_hold"] and 0 < status["control"]["lease_left_s"] <= 600
    a.close()  # the holder's connection goes; its routing id is free again
    time.sleep(0.3)
    with daemon.client() as b:
        shown = b.request("status")["control"]["holder"]
        # what a client could make of the shown name: the routing id itself (hex), or its bytes
        guess = bytes.fromhex(shown.split(":", 1)[1]) if shown.startswith("conn:") else shown.encode()
        spoof = zmq.Context.instance().socket(zmq.DEALER)
        spoof.setsockopt(zmq.ROUTING_ID, guess)
        spoof.setsockopt(zmq.LINGER, 0)
        spoof.connect(daemon.config.daemon.command_endpoint)
        try:
            spoof.send_multipart([b"", json.dumps({"id": "s", "cmd": "loop.gain", "gain": 0.1}).encode()])
            assert spoof.poll(5000)
            reply = json.loads(spoof.recv_multipart()[-1])
        finally:
            spoof.close()
            b.request("control.take", force=True)
            b.request("control.release")
        assert reply["ok"] is False and reply["error"]["code"] == "not_controller"
        assert daemon.system.loop.config.gain != 0.1


@pytest.mark.slow  # seconds: the README's command stays under 3 min
def test_an_idle_daemon_sends_heartbeats_and_describes_itself(daemon):
    beats = Listener(daemon.config, ["heartbeat"], count=3, timeout_s=10.0).join(30)
    assert len(beats) == 3 and [b["seq"] for b in beats] == list(range(beats[0]["seq"], beats[0]["seq"] + 3))
    for b in beats:
        TOPIC_MODELS["heartbeat"].model_validate(b)
        assert b["mirror_state"] == "known" and b["loop_thread_alive"]
    with daemon.client() as c:
        d = c.request("describe")
    assert set(d["commands"]) == set(messages.COMMANDS) and d["schema"] == messages.SCHEMA_VERSION
    assert "mirror.safe" not in d["controlling"] and "cancelled" in d["error_codes"]
    reply = json.loads(raw_exchange(daemon.config.daemon.command_endpoint, [b"", b'{"id":"t","cmd":"status"}'])[-1])
    assert abs(reply["time"] - time.time()) < 60  # replies carry their time


def test_any_client_may_bring_the_mirror_to_safe_and_is_named(daemon):
    events = Listener(daemon.config, ["event"], timeout_s=10.0, until=lambda m: "safe state requested" in m["message"])
    with daemon.client() as a, daemon.client() as b:
        a.request("control.take")
        try:
            with pytest.raises(DaemonError, match="not_controller"):
                b.request("loop.gain", gain=0.3)
            assert b.request("mirror.safe")["pending"] is False  # the emergency stop is never refused
        finally:
            a.request("control.release")
        who = b.request("status")["control"]["you"]
    asked = [m for m in events.join(30) if "safe state requested" in m["message"]]
    assert asked and asked[-1]["by"] == who


def _bad_values(annotation: str) -> list[tuple[str, str]]:
    """(label, JSON text) of values a field of this type must refuse."""
    out = [("string", '"x"'), ("object", "{}"), ("nan", "NaN"), ("infinity", "-Infinity"), ("overflow", "1e400")]
    if "bool" not in annotation:
        out.append(("bool", "true"))
    if "list" not in annotation:
        out.append(("list", "[1]"))
    if "int" in annotation and "list" not in annotation:
        out += [("fraction", "1.5"), ("huge", "1" + "0" * 30)]
    if "float" in annotation and "list" not in annotation:
        out.append(("huge", "1e300"))
    if "list" in annotation:
        out += [("list of strings", '["x"]'), ("list of bools", "[true]"), ("list with nan", "[0, NaN]")]
    if "None" not in annotation:
        out.append(("null", "null"))
    if "str" in annotation and "list" not in annotation:
        out = [(k, v) for k, v in out if k != "string"] + [("number", "5"), ("long", '"' + "y" * 300 + '"')]
    return out


FIELD_CASES = [
    (cmd, field, label, text)
    for cmd, model in messages.COMMANDS.items()
    for field, info in model.model_fields.items()
    if field not in ("cmd", "schema_")
    for label, text in _bad_values(str(info.annotation))
]


@pytest.mark.parametrize("cmd, field, label, text", FIELD_CASES, ids=[f"{c}.{f}={lab}" for c, f, lab, _ in FIELD_CASES])
def test_every_field_of_every_command_refuses_confused_and_non_finite_values(daemon, cmd, field, label, text):
    writes = daemon.system.devices.mirror.writes
    fields = {"id": '"fz"', "cmd": json.dumps(cmd)}
    model = messages.COMMANDS[cmd]
    for name, info in model.model_fields.items():  # the other required fields get valid values
        if info.is_required() and name not in fields:
            fields[name] = {
                "coefficients": "[0]",
                "wfs_every": "0",
                "job": '"none"',
                "gain": "0.5",
                "back": "1",
                "shot_id": '"s"',
                "window_s": "1.0",
            }[name]
    fields[field] = text
    payload = ("{" + ", ".join(f'"{k}": {v}' for k, v in fields.items()) + "}").encode()
    reply = json.loads(raw_exchange(daemon.config.daemon.command_endpoint, [b"", payload])[-1])
    assert reply["ok"] is False and reply["error"]["code"] == "bad_request", reply
    assert reply["id"] == (None if field == "id" else "fz")
    assert daemon.system.devices.mirror.writes == writes and daemon.system.jobs.running() is None


def test_the_loop_thread_vouches_for_the_mirror_only_while_no_job_holds_the_devices(daemon):
    """The heartbeat's lease (drivers/heartbeat.py) is renewed by the thread that commands the mirror: the
    loop thread when idle or stepping, not while a job holds the devices (the job vouches itself)."""
    lease, runner = daemon.system.devices.mirror.lease, daemon.system.runner
    held = runner._held
    try:
        runner._held = lambda: True
        patched = time.monotonic()
        assert wait_until(lambda: runner.heartbeat > patched, 10.0)  # a pass began after: it sees the job
        lease._until = time.monotonic() - 1.0  # lapsed: nobody vouched
        for _ in range(3):  # three more whole passes of the loop thread
            began = time.monotonic()
            assert wait_until(lambda b=began: runner.heartbeat > b, 10.0)
        assert lease.expired()  # a job "holds" the devices and says nothing: the loop thread does not cover it
    finally:
        runner._held = held
    assert wait_until(lambda: not lease.expired(), 10.0)  # idle again: the loop thread's passes renew it
