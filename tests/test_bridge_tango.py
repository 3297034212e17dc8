"""The Tango bridge in pytango's own test context (a real device server on loopback, no Tango database)
in front of a real daemon on the simulated bench: State, attributes, events, refused writes, a restart.

Skipped where pytango is not installed, unless AOCTL_REQUIRE_TANGO=1 (as .ci/run sets it)."""

from __future__ import annotations

import os
import threading

import pytest

try:
    import tango
except ImportError:
    if os.environ.get("AOCTL_REQUIRE_TANGO") == "1":
        raise
    pytest.skip("pytango not installed (pip install 'aoctl[tango]')", allow_module_level=True)

from tango import AttrQuality, DevState, EventType
from tango.test_context import MultiDeviceTestContext

from aoctl.bridge.tango import AdaptiveOptics
from tests.daemon_rig import ThreadDaemon, write_config
from tests.hv_rig import wait_until

WRITER, READER = "aoctl/ao/1", "aoctl/ao/readonly"
pytestmark = pytest.mark.slow  # a daemon and a device server for the module, and a calibration job


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    """A daemon with its interaction matrix, and two devices in front of it: one with writes allowed."""
    cfg = write_config(tmp_path_factory.mktemp("tango"))
    holder = {"daemon": ThreadDaemon(cfg)}
    with holder["daemon"].client() as c:
        assert c.wait_job(c.request("interaction.measure")["job"])["state"] == "done"
    devices = [
        {"name": WRITER, "properties": {"ConfigFile": str(cfg), "AllowWrites": True}},
        {"name": READER, "properties": {"ConfigFile": str(cfg)}},
    ]
    with MultiDeviceTestContext([{"class": AdaptiveOptics, "devices": devices}], process=False) as context:
        yield context, holder, cfg
    holder["daemon"].stop()


def state_is(proxy, *states, timeout_s: float = 30.0) -> bool:
    return wait_until(lambda: proxy.state() in states, timeout_s)


def test_state_attributes_and_events_follow_the_daemon(bench):
    context, holder, _ = bench
    ao = context.get_device(WRITER)
    assert state_is(ao, DevState.STANDBY, DevState.ON), ao.status()
    config = ao.get_attribute_config("LoopResidualWaves")
    assert config.unit == "waves" and config.format == "%.4f" and config.alarms.max_alarm == "0.25"
    assert ao.get_attribute_config("LoopGain").max_value == "1.0"
    assert ao.get_attribute_config("MirrorVoltages").unit == "V"
    assert ao.read_attribute("StrehlEstimate").quality == AttrQuality.ATTR_INVALID  # no calibration yet

    running = threading.Event()

    def on_loop(event) -> None:
        if not event.err and event.attr_value.value is True:
            running.set()

    eid = ao.subscribe_event("LoopRunning", EventType.CHANGE_EVENT, on_loop)
    try:
        ao.StartLoop()
        assert running.wait(30), "no change event for LoopRunning"
        assert state_is(ao, DevState.RUNNING) and "loop closed" in ao.status()
        assert wait_until(lambda: ao.read_attribute("LoopResidualWaves").quality == AttrQuality.ATTR_VALID, 30)
        electrodes = holder["daemon"].system.devices.mirror.n_electrodes
        assert ao.LoopResidualWaves >= 0 and ao.LoopRateHz > 0 and len(ao.MirrorVoltages) == electrodes
        assert ao.MirrorMaxVoltage > 0
    finally:
        ao.unsubscribe_event(eid)
    ao.MirrorSafe()
    # State is computed afresh; a polled attribute's read comes from the polling buffer, up to a period old
    assert state_is(ao, DevState.STANDBY) and wait_until(lambda: not ao.LoopRunning, 30)


def test_writes_are_refused_unless_allowed_and_bad_values_change_nothing(bench):
    context, holder, _ = bench
    ao, reader = context.get_device(WRITER), context.get_device(READER)
    assert state_is(reader, DevState.STANDBY, DevState.ON)
    gain = ao.LoopGain
    for bad in (float("nan"), float("inf"), 2.0, -0.1, 0.0):
        with pytest.raises(tango.DevFailed):
            ao.LoopGain = bad
    with pytest.raises((tango.DevFailed, TypeError, ValueError)):
        ao.LoopGain = "high"
    with pytest.raises((tango.DevFailed, TypeError)):
        ao.Calibrate(2.5)  # not a whole number of iterations
    with pytest.raises(tango.DevFailed, match="1..100"):
        ao.Calibrate(0)
    assert ao.LoopGain == gain and holder["daemon"].system.loop.config.gain == gain
    assert holder["daemon"].system.jobs.running() is None

    writes = holder["daemon"].system.devices.mirror.writes
    for act in (reader.StartLoop, reader.MeasureInteraction, lambda: setattr(reader, "LoopGain", 0.3)):
        with pytest.raises(tango.DevFailed) as refused:
            act()
        assert refused.value.args[0].reason == "AOCTL_WRITES_OFF"
    assert holder["daemon"].system.devices.mirror.writes == writes and not holder["daemon"].system.runner.running
    assert "--allow-writes" in reader.LastError
    reader.MirrorSafe()  # always allowed
    reader.FreezeForShot(([30.0], ["S-7"]))  # holds the mirror still: allowed like MirrorSafe
    assert wait_until(lambda: reader.ShotActive and reader.ShotId == "S-7", 10)
    assert state_is(reader, DevState.STANDBY) and "frozen for shot S-7" in reader.status()
    with pytest.raises(tango.DevFailed):
        ao.StartLoop()  # frozen: busy
    with pytest.raises(tango.DevFailed) as refused:
        reader.ReleaseShot()  # resumes the loop: a write
    assert refused.value.args[0].reason == "AOCTL_WRITES_OFF"
    ao.ReleaseShot()
    assert wait_until(lambda: not ao.ShotActive, 10)
    ao.LoopGain = 0.4
    assert wait_until(lambda: abs(ao.LoopGain - 0.4) < 1e-12, 10)
    ao.LoopGain = gain


def test_a_job_runs_and_a_daemon_restart_is_survived(bench):
    context, holder, cfg = bench
    ao = context.get_device(WRITER)
    job = ao.Calibrate(1)
    assert wait_until(lambda: ao.JobId == job, 30)
    assert wait_until(lambda: ao.JobState == "done", 300), ao.LastError
    assert wait_until(lambda: ao.read_attribute("StrehlEstimate").quality == AttrQuality.ATTR_VALID, 30)
    assert 0 < ao.StrehlEstimate and ao.FocalImage.shape[0] > 16

    holder["daemon"].stop()
    assert state_is(ao, DevState.FAULT) and "does not answer" in ao.status() and "ipc://" in ao.status()
    assert ao.read_attribute("LoopRateHz").quality == AttrQuality.ATTR_INVALID
    holder["daemon"] = ThreadDaemon(cfg)  # the same state directory: the matrix and the calibration are back
    assert state_is(ao, DevState.STANDBY, DevState.ON, timeout_s=60), ao.status()
    assert wait_until(lambda: ao.JobId == "" and ao.JobState == "idle", 10)  # the old daemon's job is gone with it
    ao.StartLoop()  # commands go through on a fresh connection
    assert state_is(ao, DevState.RUNNING)
    ao.StopLoop()
