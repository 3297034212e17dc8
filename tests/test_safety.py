"""The safety layer against adversarial commands, and its safe state on close, error, exit, SIGTERM."""

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.channels import MirrorChannels
from drivers.errors import DeviceFault, OutOfRange
from drivers.mirror import ElectrodeLayout, MirrorDriver
from drivers.projection import project
from drivers.safety import SafeMirror
from drivers.safety_limits import SafetyLimits

LAYOUT = ElectrodeLayout()
N = LAYOUT.n_electrodes
LIMITS = SafetyLimits(min_v=-200, max_v=250, max_neighbour_delta_v=120, max_step_v=30, step_interval_s=0)
PAIRS = np.array(LAYOUT.neighbours)


class RecordingDriver(MirrorDriver):
    """Keeps every vector it is sent; can be told to fail on the k-th write."""

    def __init__(self, fail_at: int | None = None) -> None:
        super().__init__()
        self.layout, self.voltage_range = LAYOUT, (-300.0, 300.0)
        self.writes: list[np.ndarray] = []
        self.held = np.zeros(N)
        self.fail_at = fail_at

    def _do_open(self) -> None:
        pass

    def _do_close(self) -> None:
        pass

    def write(self, volts):
        if self.fail_at is not None and len(self.writes) + 1 == self.fail_at:
            self.fail_at = None
            raise DeviceFault("injected fault")
        self.writes.append(np.array(volts, float))
        self.held = self.writes[-1]

    def read_back(self):
        return self.held.copy()


def assert_every_write_safe(driver: RecordingDriver, start=None) -> None:
    prev = np.zeros(N) if start is None else start
    for v in driver.writes:
        assert np.all(np.isfinite(v)) and v.min() >= LIMITS.min_v - 1e-9 and v.max() <= LIMITS.max_v + 1e-9
        assert np.max(np.abs(v[PAIRS[:, 0]] - v[PAIRS[:, 1]])) <= LIMITS.max_neighbour_delta_v + 1e-9
        assert np.max(np.abs(v - prev)) <= LIMITS.max_step_v + 1e-9
        prev = v


vectors = st.lists(
    st.one_of(
        st.floats(allow_nan=True, allow_infinity=True),
        st.floats(-400, 400),
        st.sampled_from([0.0, 250.0, -200.0, 1e300]),
    ),
    min_size=N,
    max_size=N,
).map(np.array)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(commands=st.lists(vectors, min_size=1, max_size=6))
def test_no_command_sequence_drives_the_mirror_outside_its_limits(commands):
    driver = RecordingDriver()
    with SafeMirror(driver, LIMITS) as mirror:
        for v in commands:
            before = mirror.applied()
            try:
                mirror.apply(v)
            except OutOfRange:
                assert np.array_equal(mirror.applied(), before)  # a refused command changes nothing
                continue
            assert np.allclose(mirror.applied(), v)
    assert_every_write_safe(driver)
    assert np.allclose(driver.held, LIMITS.safe_v)  # closed: safe state


@settings(max_examples=100, deadline=None)
@given(v=st.lists(st.floats(-1e4, 1e4), min_size=N, max_size=N).map(np.array))
def test_projection_always_gives_an_allowed_vector(v):
    p = project(LIMITS, v, PAIRS)
    assert LIMITS.violations(p, PAIRS) is None


def test_each_refusal_says_why():
    with SafeMirror(RecordingDriver(), LIMITS) as m:
        v = np.zeros(N)
        v[3] = np.nan
        with pytest.raises(OutOfRange, match="electrode 3 is nan"):
            m.apply(v)
        v[3] = 260
        with pytest.raises(OutOfRange, match=r"electrode 3 at 260.0 V is outside \[-200, 250\]"):
            m.apply(v)
        v[3] = 0
        i, j = PAIRS[0]
        v[i], v[j] = 100, -30
        with pytest.raises(OutOfRange, match=f"electrodes {i} and {j} differ by 130.0 V"):
            m.apply(v)
        with pytest.raises(OutOfRange, match="expected 49 voltages"):
            m.apply(np.zeros(48))


def test_large_steps_ramp_and_history_is_logged(tmp_path):
    log = tmp_path / "commands.jsonl"
    driver = RecordingDriver()
    with SafeMirror(driver, LIMITS, command_log=log) as m:
        m.apply(np.full(N, 100.0), reason="test")
        assert len(driver.writes) == 4 and np.allclose(driver.writes[-1], 100)
        assert len(m.history) == 4 and all(t > 0 for t, _ in m.history)
    lines = [json.loads(ln) for ln in log.read_text().splitlines()]
    assert len(lines) == 8 and lines[0]["reason"] == "test (ramp 1/4)" and lines[-1]["reason"].startswith("safe")
    assert_every_write_safe(driver)


def test_limits_beyond_the_driver_range_are_refused():
    with pytest.raises(ValueError, match="exceed the driver's range"):
        SafeMirror(RecordingDriver(), SafetyLimits(min_v=-400, max_v=100))
    with pytest.raises(ValueError, match="safe_v"):
        SafetyLimits(safe_v=500)


def test_driver_error_mid_ramp_ramps_to_safe_and_reraises():
    driver = RecordingDriver(fail_at=3)
    with SafeMirror(driver, LIMITS) as m:
        with pytest.raises(DeviceFault, match="injected"):
            m.apply(np.full(N, 100.0))
        assert np.allclose(m.applied(), LIMITS.safe_v)
    assert_every_write_safe(driver)


def test_recovery_ramp_is_paced_like_any_ramp():
    paced = LIMITS.model_copy(update={"step_interval_s": 0.02})
    driver = RecordingDriver()
    with SafeMirror(driver, paced) as m:
        m.apply(np.full(N, 120.0))
        driver.fail_at = len(driver.writes) + 1  # the next write fails; recovery ramps 120 V -> 0 in 4 steps
        with pytest.raises(DeviceFault):
            m.apply(np.full(N, 130.0))
        times = [t for t, _ in m.history][-4:]
        assert np.allclose(m.applied(), 0.0)
    assert min(np.diff(times)) >= 0.02


def test_channels_sum_and_refusal_is_atomic():
    driver = RecordingDriver()
    with SafeMirror(driver, LIMITS) as m:
        ch = MirrorChannels(m)
        ch.set("flat", np.full(N, 20.0))
        ch.set("loop", np.full(N, 5.0))
        assert np.allclose(m.applied(), 25) and np.allclose(ch.get("flat"), 20)
        with pytest.raises(OutOfRange):
            ch.set("calibration", np.full(N, 240.0))  # 265 V in total
        assert np.allclose(ch.get("calibration"), 0) and np.allclose(m.applied(), 25)
        with pytest.raises(OutOfRange, match="no mirror channel 'tilt'"):
            ch.set("tilt", np.zeros(N))
        ch.update({"flat": np.zeros(N), "loop": np.zeros(N)})
        assert np.allclose(ch.total(), 0)


SCRIPT = """
import os, signal, sys, time
import numpy as np
sys.path.insert(0, {root!r})
from tests.test_safety import RecordingDriver, LIMITS, N
from drivers import exit_hooks
from drivers.safety import SafeMirror
exit_hooks.install_signal_handlers()  # what every aoctl entry point does
m = SafeMirror(RecordingDriver(), LIMITS, command_log={log!r}).open()
m.apply(np.full(N, 90.0))
if {how!r} == "sigterm":
    os.kill(os.getpid(), signal.SIGTERM)
    time.sleep(5)
    print("survived SIGTERM")
elif {how!r} == "exception":
    raise RuntimeError("crash")
"""


def test_opening_a_mirror_leaves_the_signal_handlers_alone():
    import signal

    before = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    with SafeMirror(RecordingDriver(), LIMITS):
        assert (signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)) == before


@pytest.mark.parametrize("how", ["sigterm", "exception", "exit"])
def test_mirror_goes_safe_on_sigterm_crash_and_exit(tmp_path, how):
    from pathlib import Path

    log = tmp_path / "cmd.jsonl"
    root = str(Path(__file__).parents[1])
    code = textwrap.dedent(SCRIPT.format(root=root, log=str(log), how=how))
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert "survived" not in proc.stdout
    last = json.loads(log.read_text().splitlines()[-1])
    assert np.allclose(last["volts"], LIMITS.safe_v) and last["reason"].startswith("safe state")
    if how == "sigterm":
        assert proc.returncode == 128 + 15
