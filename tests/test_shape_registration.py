"""Registration by shape probes (aoctl/control/shape_registration.py): a mirror whose tip/tilt comes with coma
registers the focal camera from the spot's stretch under astigmatism on defocused planes, the tilt probes
choosing only which way up the camera is."""

import numpy as np
import pytest

from aoctl.control.registration import PROBE_ORDER, CanonicalFrames, RegistrationError
from aoctl.control.shape_registration import SHAPE_PROBE_ORDER, measure_by_shapes
from tests.focal_rig import SHAPE, Camera

ABERRATION = np.r_[0, 0, 0, 0.05, -0.04, 0.03, 0.02, -0.03, 0.01, 0.0, 0.02, 0, 0, 0, 0]
DEFOCUS = 0.5
SIGNS = np.array([1.0, -1.0])


def shape_probes(astigmatism: float = 0.3) -> np.ndarray:
    out = np.zeros((2, 4, 15))
    for p, sign in enumerate(SIGNS):
        for k, (j, s) in enumerate(SHAPE_PROBE_ORDER):
            out[p, k, 3] = sign * DEFOCUS
            out[p, k, j] = s * astigmatism
    return out


def coupled_tilt_probes(tilt: float = 0.1, coma_per_tilt: float = 0.7) -> list[np.ndarray]:
    """Tip/tilt probes as a plate whose tilt comes with coma makes them: Noll 8 with Noll 2, Noll 7 with 3."""
    out = []
    for j, sign in PROBE_ORDER:
        delta = np.zeros(15)
        delta[j] = sign * tilt
        delta[{1: 7, 2: 6}[j]] = -sign * coma_per_tilt * tilt  # against the tilt: the mean gradient nearly 0
        out.append(delta)
    return out


def seen_by(cam: Camera):
    """image_at for measure_by_shapes: the camera's image and what a WFS would have seen made (the delta)."""
    return lambda delta: (cam.render(delta), np.pad(np.asarray(delta, float), (0, max(0, 15 - len(delta)))))


@pytest.mark.parametrize(
    "turn, flip, scale",
    [(0.0, False, 0.25), (0.0, True, 0.25), (-90.0, False, 0.25), (120.0, True, 0.3), (30.0, False, 0.22)],
)
def test_flip_turn_and_pixel_scale_come_from_the_shapes_where_tilt_comes_with_coma(turn, flip, scale):
    cam = Camera(turn, flip, scale, ABERRATION)
    reg = measure_by_shapes(seen_by(cam), SHAPE, 0.0, coupled_tilt_probes(), shape_probes(), SIGNS, DEFOCUS, 0.25)
    assert reg.method == "shapes" and reg.flipped == flip
    assert abs((reg.rotation_deg - turn + 180) % 360 - 180) < 1.0
    assert abs(reg.pixel_scale / scale - 1) < 0.03 and reg.asymmetry < 0.05 and reg.shear < 1e-9
    assert "by shape probes" in reg.summary()


def test_the_turns_half_follows_the_zernike_tilt_not_the_mean_gradient():
    # the probes' coma cancels the mean gradient of their tilt (sqrt(8)/2 per wave against 1): the core still
    # moves with the Zernike tilt, and a camera turned 180 deg is told from an aligned one
    for turn in (0.0, 180.0):
        cam = Camera(turn, False, 0.25, ABERRATION)
        probes = coupled_tilt_probes(tilt=0.2, coma_per_tilt=2 / np.sqrt(8))
        reg = measure_by_shapes(seen_by(cam), SHAPE, 0.0, probes, shape_probes(), SIGNS, DEFOCUS, 0.25)
        assert abs((reg.rotation_deg - turn + 180) % 360 - 180) < 1.0


def test_frames_registered_by_shapes_map_a_mirrored_camera_pixel_for_pixel():
    cam = Camera(0.0, True, 0.25, ABERRATION)
    reg = measure_by_shapes(seen_by(cam), SHAPE, 0.0, coupled_tilt_probes(), shape_probes(), SIGNS, DEFOCUS, 0.25)
    assert CanonicalFrames(reg, SHAPE, 0.25).exact


def test_a_spot_that_does_not_stretch_or_move_is_refused_by_name():
    cam = Camera(aberration=ABERRATION)
    still = lambda delta: (cam.render(np.zeros(3)), np.pad(np.asarray(delta, float), (0, 15 - len(delta))))  # noqa: E731
    with pytest.raises(RegistrationError, match="see the mirror's shapes"):
        measure_by_shapes(still, SHAPE, 0.0, coupled_tilt_probes(), shape_probes(), SIGNS, DEFOCUS, 0.25)

    def no_tilt(delta):  # the shapes seen, the tilt probes' light not moved
        d = np.asarray(delta, float).copy()
        d[1:3] = 0.0
        d[6:8] = 0.0
        return cam.render(d), np.pad(np.asarray(delta, float), (0, 15 - len(delta)))

    with pytest.raises(RegistrationError, match="which way up"):
        measure_by_shapes(no_tilt, SHAPE, 0.0, coupled_tilt_probes(), shape_probes(), SIGNS, DEFOCUS, 0.25)


def test_a_stretch_that_is_no_turned_copy_of_the_models_is_refused():
    cam = Camera(aberration=ABERRATION)

    def skewed(delta):  # Noll 6 probes also make Noll 5: the response is sheared, as no camera turns it
        made = np.pad(np.asarray(delta, float), (0, 15 - len(delta)))
        d = made.copy()
        d[4] += 0.5 * d[5]
        return cam.render(d), made

    with pytest.raises(RegistrationError, match="not a turned copy"):
        measure_by_shapes(skewed, SHAPE, 0.0, coupled_tilt_probes(), shape_probes(), SIGNS, DEFOCUS, 0.25)


@pytest.mark.slow  # ~1 min: an interaction matrix and a calibration of its own
def test_a_plate_whose_tilt_comes_with_coma_registers_by_shapes_and_calibrates_without_a_mount(tmp_path):
    """Bench variant weak-tilt-plate on the tests' bench, no mount, the focal camera mirrored, turned 120 deg
    and at 0.3 lambda F/D per pixel: the tilt probes carry coma, so the registration goes by shapes, finds
    the camera, and the calibration raises the true Strehl by its first update."""
    from aoctl.control.acquisition import COUPLED_SHARE
    from aoctl.control.calibrate import Calibration
    from aoctl.devices import open_devices
    from aoctl.session import build_loop, build_reconstructor
    from sim.bimorph import BimorphSettings
    from sim.settings import FocalSettings
    from tests import bench_rig

    cfg = bench_rig.config(seed=4)
    cfg = cfg.model_copy(update={"sim": cfg.sim.model_copy(update={
        "mirror": BimorphSettings(plate="free", tilt_share=0.15),
        "focal": FocalSettings(flip_x=True, rotation_deg=120.0, pixel_scale=0.3),
    })})  # fmt: skip
    with open_devices(cfg) as dev:
        loop = build_loop(dev, cfg)
        loop.measure_interaction_matrix()
        loop.converge()
        cal = Calibration(loop, dev.focal_camera, build_reconstructor(cfg, (128, 128)), cfg.calibration,
                          tmp_path / "run", truth=dev.truth)  # fmt: skip
        result = cal.run()
    reg = result.registration
    assert reg.method == "shapes" and reg.companion_share > COUPLED_SHARE
    assert reg.flipped and abs((reg.rotation_deg - 120.0 + 180) % 360 - 180) < 2.0
    assert abs(reg.pixel_scale / 0.3 - 1) < 0.04
    assert result.iterations[0].true_strehl > result.initial_true_strehl + 0.2
