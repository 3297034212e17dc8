"""One host per device (drivers/ownership.py): a port another process holds is refused, with its pid, and
nothing reaches the controller; the claim goes with its holder."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from drivers.hv_controller import HVController, HVControllerOptions
from drivers.mirror import ElectrodeLayout
from drivers.ownership import DeviceBusy, DeviceClaim, holders
from drivers.safety import SafeMirror
from drivers.safety_limits import SafetyLimits
from sim.hv_emulator import EmulatedHVController
from tests.hv_rig import start_host

N = ElectrodeLayout().n_electrodes
LIMITS = SafetyLimits(min_v=-250, max_v=250, max_neighbour_delta_v=150, max_step_v=50, step_interval_s=0.002)


def mirror(port: str) -> SafeMirror:
    return SafeMirror(HVController(HVControllerOptions(port=port, timeout_s=0.3, watchdog_s=3.0)), LIMITS)


def test_a_second_open_of_the_same_port_is_refused_and_sends_nothing():
    with EmulatedHVController(N) as emu, mirror(emu.port) as first:
        first.apply(np.full(N, 40.0))
        requests = emu.requests
        with pytest.raises(DeviceBusy, match=f"serial port {emu.port} is held by another process"):
            mirror(emu.port).open()
        assert emu.requests == requests  # not one frame from the refused host
        first.apply(np.full(N, 60.0))  # the holder goes on undisturbed
        assert np.allclose(emu.volts(), 60.0, atol=0.01)


def test_a_port_held_by_another_host_process_is_refused_with_its_pid():
    with EmulatedHVController(N, latency_s=0.002) as emu:
        host = start_host(emu.port, {"limits": LIMITS.model_dump(), "options": {"timeout_s": 0.3}, "moves": 10**6})
        try:
            with pytest.raises(DeviceBusy) as refused:
                mirror(emu.port).open()
            assert f"pid {host.pid}" in str(refused.value) and "sim.hv_host" in str(refused.value)
        finally:
            host.kill()
            host.wait(10)
        # the kernel dropped the dead host's claim: the port is free again, nothing to clean up
        with mirror(emu.port) as m:
            assert np.allclose(m.applied(), 0.0, atol=0.01)


def test_a_program_that_holds_the_port_without_a_lock_is_refused_too():
    with EmulatedHVController(N) as emu:
        code = (
            "import os, sys, time; os.open(sys.argv[1], os.O_RDWR | os.O_NOCTTY); "
            "print('open', flush=True); time.sleep(60)"
        )
        terminal = subprocess.Popen([sys.executable, "-c", code, emu.port], stdout=subprocess.PIPE, text=True)
        try:
            assert terminal.stdout.readline().strip() == "open"
            assert holders(emu.port) == [terminal.pid]
            with pytest.raises(DeviceBusy, match=f"open in another process \\(pid {terminal.pid}.*took no lock"):
                mirror(emu.port).open()
            assert emu.requests == 0
        finally:
            terminal.kill()
            terminal.wait(10)


@pytest.mark.skipif(os.geteuid() == 0, reason="root opens past TIOCEXCL")
def test_the_open_port_is_exclusive():
    with EmulatedHVController(N) as emu, mirror(emu.port):
        with pytest.raises(OSError) as e:
            os.close(os.open(emu.port, os.O_RDWR | os.O_NOCTTY))
        assert e.value.errno == 16  # EBUSY


def test_named_claims_exclude_each_other_and_leave_a_shared_directory(tmp_path):
    lock_dir = tmp_path / "locks"
    with DeviceClaim.by_name("camera 40123456", "focal camera 40123456", lock_dir):
        with pytest.raises(DeviceBusy, match="focal camera 40123456 is held by another process"):
            DeviceClaim.by_name("camera 40123456", "focal camera 40123456", lock_dir)
        with DeviceClaim.by_name("camera 40999999", "WFS camera 40999999", lock_dir):
            pass  # another device: no conflict
    assert lock_dir.stat().st_mode & 0o1777 == 0o1777  # the service and lab users both make claims there
    with DeviceClaim.by_name("camera 40123456", "focal camera 40123456", lock_dir):
        pass  # released with the holder


def test_a_claim_dies_with_its_holder(tmp_path):
    code = (
        "import sys, time; from drivers.ownership import DeviceClaim; "
        "c = DeviceClaim.by_name('hv', 'HV', sys.argv[1]); print('held', flush=True); time.sleep(60)"
    )
    holder = subprocess.Popen([sys.executable, "-c", code, str(tmp_path)], stdout=subprocess.PIPE, text=True,
                              cwd=os.path.dirname(os.path.dirname(__file__)))  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(DeviceBusy):
            DeviceClaim.by_name("hv", "HV", tmp_path)
    finally:
        holder.kill()
        holder.wait(10)
    with DeviceClaim.by_name("hv", "HV", tmp_path):  # its descriptors closed as it died: the flock with them
        pass
