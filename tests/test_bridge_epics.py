"""The EPICS bridge: a real daemon process, the IOC in a process of its own, read and written with
caproto's Channel Access client over loopback (a port of its own, no broadcast)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from tests.daemon_rig import channel_access_env, free_udp_tcp_port, start_process, wait_ready, write_config
from tests.hv_rig import wait_until

caproto = pytest.importorskip("caproto", reason="the EPICS bridge is an extra: pip install 'aoctl[epics]'")

PREFIX = "TST:"


@pytest.fixture
def channel_access(monkeypatch):
    """EPICS variables for a server and client on loopback and a port of their own."""
    env = channel_access_env(free_udp_tcp_port())
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    return env


def start_ioc(cfg, env) -> subprocess.Popen:
    log = (cfg.parent / "ioc.log").open("ab")
    cmd = [sys.executable, "-m", "aoctl", "bridge", "epics", "--config", str(cfg), "--prefix", PREFIX]
    return subprocess.Popen(cmd, stdout=log, stderr=log, env={**os.environ, **env})


def ioc_log(cfg) -> str:
    path = cfg.parent / "ioc.log"
    return path.read_text()[-3000:] if path.exists() else ""


@pytest.mark.slow
def test_the_ioc_shows_the_daemon_and_sends_its_commands(tmp_path, channel_access):
    from caproto import AlarmSeverity, AlarmStatus
    from caproto.sync.client import read, write
    from caproto.threading.client import Context

    def value(pv: str):
        data = read(PREFIX + pv, timeout=10.0, repeater=False).data
        v = data[0]
        return v.decode() if isinstance(v, bytes) else v

    def text(pv: str) -> str:
        data = read(PREFIX + pv, timeout=10.0, repeater=False).data
        raw = data[0] if len(data) and isinstance(data[0], bytes) else bytes(data)
        return raw.rstrip(b"\0").decode()

    cfg = write_config(tmp_path)
    daemon = start_process(cfg)
    ioc = None
    try:
        wait_ready(cfg, daemon)
        ioc = start_ioc(cfg, channel_access)

        def connected() -> bool:
            try:
                return value("CONNECTED") == 1
            except (TimeoutError, caproto.CaprotoError, OSError):
                return False

        assert wait_until(connected, 60.0), ioc_log(cfg)
        assert value("LOOP:RUNNING") == 0 and value("MIRROR:STATE") == "known"
        # not measured yet (the loop never ran, no calibration): INVALID with UDF, not a plain 0.0
        for name in ("LOOP:RATE_HZ", "STREHL"):
            undefined = read(PREFIX + name, data_type="time", timeout=10.0, repeater=False)
            assert undefined.metadata.severity == AlarmSeverity.INVALID_ALARM, name
            assert undefined.metadata.status == AlarmStatus.UDF, name
        assert wait_until(lambda: value("HEARTBEAT") > 0, 10.0)  # the heartbeat topic reaches the PV

        # a command the daemon refuses: the put fails and CMD:ERROR says why
        with pytest.raises(caproto.ErrorResponseReceived):
            write(PREFIX + "LOOP:START", 1, notify=True, timeout=10.0, repeater=False)
        assert "not_ready" in text("CMD:ERROR")

        # jobs: the interaction matrix, followed on JOB:STATE
        write(PREFIX + "INTERACTION:MEASURE", 1, notify=True, timeout=10.0, repeater=False)
        assert wait_until(lambda: value("JOB:STATE") == "done", 120.0), ioc_log(cfg)
        assert value("JOB:KIND") == "interaction.measure"

        # a fraction where a whole number is meant is refused, not truncated
        with pytest.raises(caproto.ErrorResponseReceived):
            write(PREFIX + "CALIBRATE", 2.5, notify=True, timeout=10.0, repeater=False)
        assert "whole number" in text("CMD:ERROR") and value("JOB:KIND") == "interaction.measure"

        write(PREFIX + "LOOP:GAIN", 0.4, notify=True, timeout=10.0, repeater=False)
        assert wait_until(lambda: abs(value("LOOP:GAIN_RBV") - 0.4) < 1e-9, 10.0)
        write(PREFIX + "LOOP:START", 1, notify=True, timeout=10.0, repeater=False)
        assert wait_until(lambda: value("LOOP:RUNNING") == 1 and value("LOOP:STEPS") > 3, 30.0)
        rms = read(PREFIX + "LOOP:RMS_PX", data_type="time", timeout=10.0, repeater=False)
        assert rms.metadata.severity == AlarmSeverity.NO_ALARM and rms.data[0] >= 0
        # each PV is posted only when it changes: a status PV at most at the poll rate (2 Hz), a PV that
        # does not change not at all (caproto's shared group alarm posted every PV on every alarm write)
        counts = {"LOOP:RMS_PX": 0, "LOOP:GAIN_RBV": 0}
        monitors = Context()
        try:
            subs, callbacks = [], []  # caproto holds callbacks weakly: keep them
            for pv in monitors.get_pvs(*(PREFIX + name for name in counts), timeout=10.0):
                pv.wait_for_connection(timeout=10.0)
                name = pv.name[len(PREFIX) :]
                callbacks.append(lambda sub, response, name=name: counts.__setitem__(name, counts[name] + 1))
                subs.append(pv.subscribe(data_type="time"))
                subs[-1].add_callback(callbacks[-1])
            time.sleep(5.0)
            for sub in subs:
                sub.clear()
        finally:
            monitors.disconnect()
        assert 1 <= counts["LOOP:RMS_PX"] <= 1 + 2 * 5.0 + 2, counts  # the first value, then <= 2 Hz
        assert counts["LOOP:GAIN_RBV"] == 1, counts  # unchanged: the first value only

        # a shot: the id, then the window; the loop pauses and resumes after
        write(PREFIX + "SHOT:ID", "S-42", notify=True, timeout=10.0, repeater=False)
        write(PREFIX + "SHOT:FREEZE", 1.5, notify=True, timeout=10.0, repeater=False)
        assert wait_until(lambda: value("SHOT:ACTIVE") == 1, 10.0)
        assert "shot S-42" in text("EVENT")
        assert wait_until(lambda: value("SHOT:ACTIVE") == 0 and value("LOOP:RUNNING") == 1, 30.0)

        write(PREFIX + "MIRROR:SAFE", 1, notify=True, timeout=10.0, repeater=False)
        assert wait_until(lambda: value("LOOP:RUNNING") == 0, 10.0)
        assert wait_until(lambda: "safe" in text("EVENT"), 10.0)  # the event topic reaches the PV

        # the daemon goes away: every status PV turns INVALID with a COMM alarm
        daemon.send_signal(signal.SIGTERM)
        assert daemon.wait(60) == 0
        assert wait_until(lambda: value("CONNECTED") == 0, 20.0)
        gone = read(PREFIX + "LOOP:RMS_PX", data_type="time", timeout=10.0, repeater=False)
        assert gone.metadata.severity == AlarmSeverity.INVALID_ALARM
        assert ioc.poll() is None  # the IOC lives on, waiting for the daemon
        # a new daemon on the same endpoint: the IOC follows it (it does not keep asking for the old job)
        daemon = start_process(cfg)
        wait_ready(cfg, daemon)
        assert wait_until(connected, 60.0), ioc_log(cfg)
        assert value("JOB:STATE") == "idle" and value("MIRROR:STATE") == "known"
        write(PREFIX + "INTERACTION:MEASURE", 1, notify=True, timeout=10.0, repeater=False)
        assert wait_until(lambda: value("JOB:STATE") == "done", 120.0), ioc_log(cfg)
    finally:
        for p in (ioc, daemon):
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGINT if p is ioc else signal.SIGTERM)
                try:
                    p.wait(20)
                except subprocess.TimeoutExpired:
                    p.kill()


def test_the_ioc_serves_on_loopback_unless_an_interface_is_named(monkeypatch):
    from aoctl.bridge.epics import choose_interfaces
    from aoctl.daemon.settings import DaemonSettings

    monkeypatch.delenv("EPICS_CAS_INTF_ADDR_LIST", raising=False)
    default = DaemonSettings().epics.interfaces
    assert choose_interfaces(None, default) == ["127.0.0.1"]
    assert choose_interfaces(["0.0.0.0"], default) == ["0.0.0.0"]  # a flag is deliberate
    monkeypatch.setenv("EPICS_CAS_INTF_ADDR_LIST", "10.1.2.3 127.0.0.1")  # so is the EPICS variable
    assert choose_interfaces(None, default) == ["10.1.2.3", "127.0.0.1"]
