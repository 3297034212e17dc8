"""A lab's driver package, installed the way pip installs one (a dist-info with entry points on the
path): its drivers share one bench through the DriverContext, offer its truth, pass the test kit, and
a driver that fails is one line, not an internal error."""

from __future__ import annotations

import textwrap

import numpy as np
import pytest

from aoctl.config import Config
from aoctl.core.errors import InputError
from aoctl.devices import open_devices
from drivers import testkit
from drivers.errors import OutOfRange
from drivers.mirror import ElectrodeLayout
from drivers.registry import DriverContext, DriverFailed, make_camera, make_mirror

PACKAGE = '''
"""acme_aoctl: a lab's simulator packaged as aoctl drivers (for the tests)."""
from sim.bench import SimulatedBench
from sim.devices import SimFocalCamera, SimMirror, SimShackHartmannCamera


def _bench(context):
    if "bench" not in context.shared:
        context.shared["bench"] = SimulatedBench(layout=context.layout)
        context.offer_truth(context.shared["bench"])
    return context.shared["bench"]


def make_mirror(options, layout, context=None):
    if options.get("fail"):
        raise OSError(2, "No such file or directory", "/dev/ttyACME9")
    return SimMirror(_bench(context))


def make_camera(options, context=None):
    cls = SimShackHartmannCamera if context.role == "wfs" else SimFocalCamera
    return cls(_bench(context))


def make_old_style_camera(options):
    return SimFocalCamera(SimulatedBench())


def make_tiptilt(options, limits, context=None):
    from sim.devices import SimTipTiltMount

    if options.get("wrong"):
        return object()
    return SimTipTiltMount(_bench(context), limits)
'''

ENTRY_POINTS = """
[aoctl.mirrors]
acme-hv = acme_aoctl:make_mirror

[aoctl.cameras]
acme-cam = acme_aoctl:make_camera
acme-old = acme_aoctl:make_old_style_camera

[aoctl.tiptilt]
acme-tt = acme_aoctl:make_tiptilt
"""


@pytest.fixture
def acme(tmp_path, monkeypatch):
    (tmp_path / "acme_aoctl.py").write_text(PACKAGE)
    info = tmp_path / "acme_aoctl-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: acme-aoctl\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(textwrap.dedent(ENTRY_POINTS))
    monkeypatch.syspath_prepend(str(tmp_path))
    yield


def acme_config(**mirror_options) -> Config:
    base = Config()
    return base.model_copy(
        update={
            "mirror": base.mirror.model_copy(
                update={"driver": "acme-hv", "options": mirror_options, "layout": ElectrodeLayout()}
            ),
            "wfs_camera": base.wfs_camera.model_copy(update={"driver": "acme-cam"}),
            "focal_camera": base.focal_camera.model_copy(update={"driver": "acme-cam"}),
        }
    )


def test_a_driver_package_shares_its_bench_and_offers_its_truth(acme):
    config = acme_config()
    with open_devices(config) as devices:
        bench = devices.mirror.driver.bench
        assert devices.wfs_camera.bench is bench and devices.focal_camera.bench is bench
        assert devices.truth is bench and devices.simulated == ()
        assert 0 < devices.truth.true_strehl() <= 1


def test_a_failing_driver_is_one_line_and_leaves_nothing_open(acme):
    config = acme_config(fail=True)
    with pytest.raises(DriverFailed, match=r"driver 'acme-hv' failed to start: .*ttyACME9"):
        open_devices(config)


def test_factories_without_a_context_still_load_and_a_bad_truth_is_refused(acme):
    assert make_camera("acme-old", {}).sensor_shape == (128, 128)
    context = DriverContext("focal", ElectrodeLayout())
    with pytest.raises(ValueError, match="truth"):
        context.offer_truth(object())


@pytest.mark.parametrize("check", testkit.MIRROR_CHECKS + testkit.CAMERA_CHECKS, ids=lambda c: c.__name__)
def test_the_kit_runs_on_a_plugged_in_driver(acme, check):
    context = DriverContext("focal", ElectrodeLayout())
    if check in testkit.MIRROR_CHECKS:
        testkit.run(check, lambda: make_mirror("acme-hv", {}, context.layout, context))
    else:
        testkit.run(check, lambda: make_camera("acme-cam", {}, context))
    assert isinstance(context.truth.true_strehl(), float) and np.isfinite(context.truth.true_strehl())


def test_a_plugged_in_tip_tilt_mount_gets_its_limits_and_shares_the_bench(acme):
    base = acme_config()
    limits = {"x_urad": [-200.0, 200.0], "y_urad": [-50.0, 50.0]}
    config = base.model_copy(update={"tiptilt": base.tiptilt.model_validate({"driver": "acme-tt", "limits": limits})})
    with open_devices(config) as devices:
        mount = devices.tiptilt
        assert mount.bench is devices.mirror.driver.bench and mount.limits.y_urad == (-50.0, 50.0)
        mount.move_to(np.array([100.0, -50.0]))
        assert np.array_equal(mount.position(), [100.0, -50.0])
        with pytest.raises(OutOfRange, match="y -60.0 urad is outside"):
            mount.move_to(np.array([0.0, -60.0]))
    wrong = config.model_copy(update={"tiptilt": config.tiptilt.model_copy(update={"options": {"wrong": True}})})
    with pytest.raises(InputError, match="did not return a TipTiltMount"):
        open_devices(wrong)
