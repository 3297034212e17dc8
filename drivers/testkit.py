"""The device contracts as a test kit: what aoctl assumes of every mirror driver and camera.

A lab's driver package runs these against its own driver (docs/drivers.md), as aoctl runs them
against every driver it ships (tests/test_device_contracts.py):

    import pytest
    from drivers.testkit import CAMERA_CHECKS, MIRROR_CHECKS, run

    @pytest.mark.parametrize("check", MIRROR_CHECKS)
    def test_acme_mirror(check):
        run(check, lambda: acme_aoctl.make_mirror({"port": EMULATOR_PORT}, LAYOUT))

    @pytest.mark.parametrize("check", CAMERA_CHECKS)
    def test_acme_camera(check):
        run(check, lambda: acme_aoctl.make_camera({"serial": "test"}))

Each check takes a factory returning a fresh, unopened device and fails with an AssertionError
that says what the driver did; `run` closes every device the check made, whatever happened.
The mirror checks write voltages within +-60 V (and 150 V behind the safety layer): run them on
an emulator or a mirror that tolerates that.

The fault checks also take `fault(device)`, a context manager inside which the device fails as
the lab's own can (its emulator stops answering, its cable is pulled, the camera is killed):

    @pytest.mark.parametrize("check", MIRROR_FAULT_CHECKS)
    def test_acme_mirror_faults(check):
        run_fault(check, lambda: acme_aoctl.make_mirror(...), emulator_silent)

A fault must give a DeviceError within FAULT_BOUND_S (not a hang, not another exception), and
the device must work again once the fault is over.  The lifecycle and frame checks follow what
python-microscope's device test mixins check: idempotent open and close, reopening, frames whose
shape and dtype follow the settings.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from contextlib import AbstractContextManager

import numpy as np

from .base import Device
from .camera import Camera
from .errors import DeviceError, NotOpen, OutOfRange
from .mirror import MirrorDriver
from .safety import SafeMirror, SafetyLimits

MirrorFactory = Callable[[], MirrorDriver]
CameraFactory = Callable[[], Camera]
Fault = Callable[[Device], AbstractContextManager]  # inside it, the device fails
FAULT_BOUND_S = 60.0  # a call on a failed device must end (raise) within this; generous: it catches hangs
BACK_TRIES = 20  # grabs (0.5 s apart) a camera may take to deliver again once its fault is over
LIMITS = SafetyLimits(min_v=-200, max_v=200, max_neighbour_delta_v=150, max_step_v=40, step_interval_s=0)


def run(check: Callable[[Callable[[], Device]], None], make: Callable[[], Device]) -> None:
    """check(factory) with every device the factory made closed afterwards, whatever the check did."""
    made: list[Device] = []

    def tracked() -> Device:
        made.append(make())
        return made[-1]

    try:
        check(tracked)
    finally:
        for device in made:
            device.close()


def run_fault(check: Callable[[Callable[[], Device], Fault], None], make: Callable[[], Device], fault: Fault) -> None:
    """check(factory, fault), every device the factory made closed afterwards."""
    run(lambda tracked: check(tracked, fault), make)


def _error_within(call: Callable[[], object], bound_s: float = FAULT_BOUND_S) -> BaseException | None:
    """What `call` raised (None if it returned); AssertionError if it did not end within bound_s."""
    out: list[BaseException | None] = [None]

    def target() -> None:
        try:
            call()
        except BaseException as e:  # noqa: BLE001 - whatever it raised is the answer
            out[0] = e

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    thread.join(bound_s)
    assert not thread.is_alive(), f"a call on the failed device hung for more than {bound_s:g} s"
    return out[0]


def _allowed(n: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-60, 60, n)


def _raises(kinds, call) -> bool:
    try:
        call()
    except kinds:
        return True
    return False


# --- mirrors -----------------------------------------------------------------------------
def mirror_describes_itself_before_it_is_opened(make: MirrorFactory) -> None:
    m = make()
    n = m.layout.n_electrodes
    assert m.n_electrodes == n and not m.is_open, "a new driver is closed and has one channel per electrode"
    lo, hi = m.voltage_range
    assert lo < 0 < hi, f"voltage_range {m.voltage_range} must span 0"
    assert m.settle_s >= 0 and m.resolution_v >= 0
    assert set(m.safety_report()) >= {"watchdog_s", "firmware_limits", "armed"}
    assert _raises(NotOpen, lambda: m.write(np.zeros(n))), "write() before open() must raise NotOpen"


def mirror_holds_what_it_was_sent(make: MirrorFactory) -> None:
    m = make()
    with m:
        for seed in range(3):
            v = _allowed(m.n_electrodes, seed)
            m.write(v)
            held = m.read_back()
            assert held.shape == (m.n_electrodes,), f"read_back() gave shape {held.shape}"
            assert np.abs(held - m.quantize(v)).max() <= 1e-9 + m.resolution_v, "read_back() differs from the write"
            assert np.abs(m.quantize(v) - v).max() <= m.resolution_v / 2 + 1e-9, "quantize() moves more than a code"


def mirror_refuses_bad_vectors_and_keeps_what_it_held(make: MirrorFactory) -> None:
    m = make()
    with m:
        n = m.n_electrodes
        m.write(_allowed(n, 7))
        before = m.read_back()
        _, hi = m.voltage_range
        for name, wrong in (("short", np.zeros(n - 1)), ("NaN", np.full(n, np.nan)), ("beyond", np.full(n, hi + 50))):
            assert _raises((DeviceError, ValueError), lambda w=wrong: m.write(w)), f"a {name} vector was accepted"
            assert np.allclose(m.read_back(), before), f"a refused {name} vector changed the outputs"


def mirror_behind_the_safety_layer_ramps_and_ends_safe(make: MirrorFactory) -> None:
    m = make()
    safe = SafeMirror(m, LIMITS)
    with safe:
        target = np.full(m.n_electrodes, 150.0)
        safe.apply(target)
        assert np.allclose(m.read_back(), target, atol=m.resolution_v + 1e-9), "a ramped command did not arrive"
        assert _raises(OutOfRange, lambda: safe.apply(np.full(m.n_electrodes, 250.0)))
        assert np.allclose(m.read_back(), target, atol=m.resolution_v + 1e-9), "a refused command moved the mirror"
    m.open()  # what the controller holds after the layer closed: the safe state
    try:
        assert np.allclose(m.read_back(), LIMITS.safe_v, atol=m.resolution_v + 1e-9), "closing did not end safe"
    finally:
        m.close()


def mirror_opens_and_closes_in_any_order(make: MirrorFactory) -> None:
    m = make()
    n = m.n_electrodes
    m.close()  # closing a closed driver: nothing
    m.open()
    m.open()  # opening an open one: nothing
    assert m.is_open, "open() twice left the driver closed"
    v = _allowed(n, 11)
    m.write(v)
    assert np.abs(m.read_back() - m.quantize(v)).max() <= 1e-9 + m.resolution_v
    m.close()
    m.close()
    assert not m.is_open and _raises(NotOpen, lambda: m.write(v)), "write() after close() must raise NotOpen"
    m.status()  # a closed driver still describes itself
    m.safety_report()
    m.open()  # and opens again
    try:
        w = _allowed(n, 12)
        m.write(w)
        assert np.abs(m.read_back() - m.quantize(w)).max() <= 1e-9 + m.resolution_v, "reopened, it did not hold"
    finally:
        m.close()


MIRROR_CHECKS = (
    mirror_describes_itself_before_it_is_opened,
    mirror_holds_what_it_was_sent,
    mirror_refuses_bad_vectors_and_keeps_what_it_held,
    mirror_behind_the_safety_layer_ramps_and_ends_safe,
    mirror_opens_and_closes_in_any_order,
)


def mirror_whose_link_fails_is_said_and_works_once_it_is_back(make: MirrorFactory, fault: Fault) -> None:
    m = make()
    with SafeMirror(m, LIMITS) as safe:
        safe.apply(_allowed(m.n_electrodes, 21))
        with fault(m):
            error = _error_within(lambda: safe.apply(_allowed(m.n_electrodes, 22)))
        assert isinstance(error, DeviceError), f"a write on a failed link gave {error!r}, not a DeviceError"
    with SafeMirror(m, LIMITS) as again:  # the link back: opened again, it works
        v = _allowed(m.n_electrodes, 23)
        again.apply(v)
        assert np.abs(m.read_back() - m.quantize(v)).max() <= 1e-9 + m.resolution_v, "after the fault, not held"


MIRROR_FAULT_CHECKS = (mirror_whose_link_fails_is_said_and_works_once_it_is_back,)


# --- cameras -----------------------------------------------------------------------------
def camera_refuses_to_grab_before_it_is_opened(make: CameraFactory) -> None:
    assert _raises(NotOpen, make().grab), "grab() before open() must raise NotOpen"


def camera_gives_numbered_frames_of_its_sensor_and_bit_depth(make: CameraFactory) -> None:
    cam = make()
    with cam:
        frames = [cam.grab() for _ in range(3)]
        rows, cols = cam.sensor_shape
        status = cam.status()
    for f in frames:
        assert f.pixels.shape == (rows, cols), f"frame {f.pixels.shape}, sensor_shape {(rows, cols)}"
        assert f.pixels.dtype in (np.uint8, np.uint16), f"pixels must be uint8 or uint16, not {f.pixels.dtype}"
        assert int(f.pixels.max()) <= 2**cam.bit_depth - 1 and f.bit_depth == cam.bit_depth
        assert f.exposure_s > 0 and f.exposure_started <= f.delivered_monotonic, "exposure after delivery"
    numbers = [f.frame_number for f in frames]
    assert numbers == list(range(numbers[0], numbers[0] + 3)), f"frame numbers {numbers}"
    assert [f.delivered_monotonic for f in frames] == sorted(f.delivered_monotonic for f in frames)
    assert status["frames"] == numbers[-1] and status["sensor"] == [rows, cols] and status["open"]


def camera_applies_its_settings_and_refuses_an_roi_beyond_the_sensor(make: CameraFactory) -> None:
    cam = make()
    with cam:  # a file or a device may tell its sensor only once open
        rows, cols = cam.sensor_shape
        cam.configure(exposure_s=0.002, gain=1.0)
        cam.configure(roi={"x": 2, "y": 4, "width": cols // 2, "height": rows // 2})
        f = cam.grab()
        assert f.pixels.shape == (rows // 2, cols // 2) == cam.frame_shape, "the ROI was not applied"
        assert abs(f.exposure_s - 0.002) <= 0.001, f"exposure 0.002 s set, {f.exposure_s} s reported"
        before = cam.settings
        assert _raises(OutOfRange, lambda: cam.configure(roi={"x": cols - 4, "y": 0, "width": 16, "height": 16}))
        assert _raises(OutOfRange, lambda: cam.configure(exposure_s=-1.0))
        assert cam.settings == before, "a refused setting changed the camera"


def camera_opens_and_closes_in_any_order(make: CameraFactory) -> None:
    cam = make()
    cam.close()  # closing a closed camera: nothing
    cam.open()
    cam.open()  # opening an open one: nothing
    rows, cols = cam.sensor_shape
    cam.configure(roi={"x": 0, "y": 0, "width": cols // 2, "height": rows // 2})
    assert cam.grab().pixels.shape == (rows // 2, cols // 2)
    cam.close()
    cam.close()
    assert not cam.status()["open"] and _raises(NotOpen, cam.grab), "grab() after close() must raise NotOpen"
    cam.open()  # and opens again, with the settings it had
    try:
        assert cam.grab().pixels.shape == (rows // 2, cols // 2), "reopened, the camera lost its ROI"
    finally:
        cam.close()


def camera_frames_follow_their_settings(make: CameraFactory) -> None:
    cam = make()
    with cam:
        rows, cols = cam.sensor_shape
        dtype = np.uint8 if cam.bit_depth <= 8 else np.uint16
        for roi in (None, {"x": 0, "y": 0, "width": cols // 4 * 2, "height": rows // 4 * 2}):
            cam.configure(roi=roi)
            for exposure_s in (0.001, 0.004):
                cam.configure(exposure_s=exposure_s)
                f = cam.grab()
                assert f.pixels.shape == cam.frame_shape, f"a {f.pixels.shape} frame, {cam.frame_shape} set"
                assert f.pixels.dtype == dtype, f"{f.pixels.dtype} pixels from a {cam.bit_depth}-bit camera"
                assert f.bit_depth == cam.bit_depth and int(f.pixels.max()) <= 2**cam.bit_depth - 1
                assert abs(f.exposure_s - exposure_s) <= 0.1 * exposure_s + 1e-5, (
                    f"exposure {exposure_s} s set, {f.exposure_s} s reported"
                )


CAMERA_CHECKS = (
    camera_refuses_to_grab_before_it_is_opened,
    camera_gives_numbered_frames_of_its_sensor_and_bit_depth,
    camera_applies_its_settings_and_refuses_an_roi_beyond_the_sensor,
    camera_opens_and_closes_in_any_order,
    camera_frames_follow_their_settings,
)


def camera_that_stops_is_said_and_delivers_again_once_it_is_back(make: CameraFactory, fault: Fault) -> None:
    cam = make()
    with cam:
        cam.grab()
        with fault(cam):
            error = _error_within(lambda: cam.grab(timeout_s=1.0))
        assert isinstance(error, DeviceError), f"a grab from a stopped camera gave {error!r}, not a DeviceError"
        for _ in range(BACK_TRIES):  # a driver may take a few grabs to open it again
            try:
                frame = cam.grab(timeout_s=2.0)
                break
            except DeviceError:
                time.sleep(0.5)
        else:
            raise AssertionError(f"the camera delivered nothing in {BACK_TRIES} grabs after its fault was over")
        assert frame.pixels.shape == cam.frame_shape


CAMERA_FAULT_CHECKS = (camera_that_stops_is_said_and_delivers_again_once_it_is_back,)
