"""The bench checks (aoctl/control/bench_checks.py) on the simulated bench: all pass on a sound bench, and each
one fails on the bench fault it is there to find."""

from __future__ import annotations

import numpy as np
import pytest

from aoctl.control import bench_checks
from aoctl.devices import open_devices
from aoctl.session import build_loop
from drivers.cameras import ReplayCamera, ReplayCameraOptions
from sim.bimorph import BimorphSettings
from tests.bench_rig import config

pytestmark = pytest.mark.slow  # a bench of their own and its interaction matrix: the README's command stays under 3 min


def _bench(cfg):
    dev = open_devices(cfg)
    loop = build_loop(dev, cfg)
    loop.measure_interaction_matrix()
    loop.converge(40)
    return dev, loop


@pytest.fixture(scope="module")
def sound():
    cfg = config()
    dev, loop = _bench(cfg)
    with dev:
        yield cfg, dev, loop


def by_name(checks) -> dict[str, bench_checks.BenchCheck]:
    return {c.name: c for c in checks}


def test_a_sound_bench_passes_every_check_and_is_left_as_it_was(sound):
    cfg, dev, loop = sound
    offsets, reference = dev.channels.get("calibration"), loop.reference.copy()
    seen = loop.modal.coefficients(loop.measure())
    exposures = dev.wfs_camera.settings.exposure_s, dev.focal_camera.settings.exposure_s
    report = bench_checks.check_bench(loop, dev.focal_camera, cfg.calibration)
    assert report.passed, [c.says for c in report.checks if not c.passed]
    assert len(report.checks) == 8
    assert min(report.tip_tilt_stroke_waves) > 1.0 and min(report.defocus_stroke_waves) > 1.0  # this plate
    # left as it was: the same offsets, reference and exposures, the loop holding the same wavefront
    assert np.array_equal(dev.channels.get("calibration"), offsets) and np.array_equal(loop.reference, reference)
    assert np.abs(loop.modal.coefficients(loop.measure()) - seen).max() < 0.02
    assert (dev.wfs_camera.settings.exposure_s, dev.focal_camera.settings.exposure_s) == exposures


def test_a_focal_camera_that_does_not_see_the_mirror_fails(sound, tmp_path):
    cfg, dev, loop = sound
    rng = np.random.default_rng(0)
    np.savez(tmp_path / "rec.npz", frames=rng.poisson(200, (4, 128, 128)).astype(np.uint16))
    with ReplayCamera(ReplayCameraOptions(path=str(tmp_path / "rec.npz"), bit_depth=12)) as elsewhere:
        seen = by_name(bench_checks.mirror_moves_what_the_cameras_see(loop, elsewhere, cfg.calibration))
    assert seen["the WFS sees the mirror"].passed
    assert not seen["the focal camera sees the mirror"].passed
    assert "does not see what the mirror does" in seen["the focal camera sees the mirror"].says


class _Late:
    """A camera that delivers the frame before the one asked for (a free-running camera's buffered frame)."""

    def __init__(self, camera):
        self.camera, self._held = camera, None

    def grab(self, timeout_s: float = 2.0):
        frame = self.camera.grab(timeout_s)
        held, self._held = self._held, frame
        return frame if held is None else held

    def __getattr__(self, name):
        return getattr(self.camera, name)


def test_a_camera_that_delivers_old_frames_fails_the_settling_check(sound):
    cfg, dev, loop = sound
    late = _Late(dev.focal_camera)
    late.grab()
    checks = by_name(bench_checks.frames_after_a_write_show_it(loop, late))
    assert checks["the WFS frame after a write"].passed
    old = checks["the focal camera frame after a write"]
    assert not old.passed and old.figure < 0.5 and "delivers old frames" in old.says


class _FixedExposure:
    """A camera that reports the exposure asked for but always exposes 1 ms."""

    def __init__(self, camera):
        self.camera = camera

    def configure(self, **changes):
        return self.camera.configure(**{k: v for k, v in changes.items() if k != "exposure_s"})

    @property
    def settings(self):
        return self.camera.settings

    def grab(self, timeout_s: float = 2.0):
        from dataclasses import replace

        return replace(self.camera.grab(timeout_s), exposure_s=self._asked)

    def __getattr__(self, name):
        return getattr(self.camera, name)


def test_a_camera_that_ignores_its_exposure_fails(sound):
    cfg, dev, loop = sound
    fixed = _FixedExposure(dev.focal_camera)
    asked = []
    own = fixed.configure

    def configure(**changes):
        if "exposure_s" in changes:
            asked.append(changes["exposure_s"])
            fixed._asked = changes["exposure_s"]
        return own(**changes)

    fixed.configure = configure
    fixed._asked = dev.focal_camera.settings.exposure_s
    checks = by_name(bench_checks.signal_follows_exposure(loop, fixed))
    assert checks["the WFS signal follows its exposure"].passed
    ignored = checks["the focal camera signal follows its exposure"]
    assert not ignored.passed and "does not apply (or misreports) its exposure" in ignored.says
    assert len(asked) >= 3


def test_a_plate_with_little_tilt_stroke_of_its_own_is_checked_for_the_shape_probes():
    """A free plate with none of its own tip/tilt (tilt_share 0: what it makes comes only from the pupil's crop
    of its bending) behind limits of +-150 V: under 0.1 waves of tilt, as on the independent bench, so the
    registration goes by shapes, which it makes; behind limits of +-4 V it makes too little of those as well."""
    cfg = config()
    safety = cfg.mirror.safety.model_copy(update={"min_v": -150.0, "max_v": 150.0})
    cfg = cfg.model_copy(update={
        "sim": cfg.sim.model_copy(update={"mirror": BimorphSettings(plate="free", tilt_share=0.0)}),
        "mirror": cfg.mirror.model_copy(update={"safety": safety}),
    })  # fmt: skip
    dev, loop = _bench(cfg)
    with dev:
        tilt, defocus, checks = bench_checks.strokes(loop, cfg.calibration)
    stroke = by_name(checks)
    assert min(tilt) < bench_checks.MIN_PROBE_WAVES
    registration = stroke["registration stroke"]
    assert registration.passed and registration.figure > 0.95 * bench_checks.SHAPE_PROBE_WAVES
    assert "goes by shapes" in registration.says
    assert stroke["defocus stroke"].passed  # a bimorph's own: curvature
    tight = cfg.mirror.safety.model_copy(update={"min_v": -4.0, "max_v": 4.0})
    cfg = cfg.model_copy(update={  # pokes within the limits
        "mirror": cfg.mirror.model_copy(update={"safety": tight}), "loop": cfg.loop.model_copy(update={"poke_v": 2.0}),
    })  # fmt: skip
    dev, loop = _bench(cfg)
    with dev:
        _, _, checks = bench_checks.strokes(loop, cfg.calibration)
    registration = by_name(checks)["registration stroke"]
    assert not registration.passed and registration.figure < bench_checks.MIN_SHAPE_WAVES


def test_the_same_plate_with_a_tip_tilt_mount_passes_the_tip_tilt_check_by_the_mounts_stroke():
    cfg = config()
    safety = cfg.mirror.safety.model_copy(update={"min_v": -150.0, "max_v": 150.0})
    cfg = cfg.model_copy(update={
        "sim": cfg.sim.model_copy(update={"mirror": BimorphSettings(plate="free", tilt_share=0.0)}),
        "mirror": cfg.mirror.model_copy(update={"safety": safety}),
        "tiptilt": cfg.tiptilt.model_copy(update={"driver": "sim"}),
    })  # fmt: skip
    dev, loop = _bench(cfg)
    with dev:
        tilt, _, checks = bench_checks.strokes(loop, cfg.calibration)
    stroke = by_name(checks)["registration stroke"]
    # +-1000 urad at 0.004 waves per urad, the axes turned 12 deg: about 4 waves each way, from where it stands
    assert stroke.passed and 3.5 < min(tilt) < 4.2
    assert stroke.says.startswith("the tip/tilt mount makes")


def test_aoctl_check_bench_prints_a_line_per_check_and_exits_by_them(tmp_path, capsys):
    from aoctl.cli.main import main
    from tests.daemon_rig import write_config

    cfg = write_config(tmp_path)
    assert main(["--config", str(cfg), "check-bench", "--json"]) == 0
    report = bench_checks.BenchReport.model_validate_json(capsys.readouterr().out)
    assert report.passed and len(report.checks) == 8
    weak = tmp_path / "weak.toml"  # the plate without tip/tilt stroke of its own behind +-4 V, as above
    text = cfg.read_text().replace("[mirror.safety]\n", "[mirror.safety]\nmin_v = -4.0\nmax_v = 4.0\n")
    text = text.replace("[loop]\n", "[loop]\npoke_v = 2.0\n")
    weak.write_text(text + '\n[sim.mirror]\nplate = "free"\ntilt_share = 0.0\n')
    assert main(["--config", str(weak), "check-bench"]) == 1
    lines = capsys.readouterr().out.splitlines()
    assert any(line.startswith("FAIL") and "registration stroke" in line for line in lines)
    assert lines[-1].startswith("a check failed")
