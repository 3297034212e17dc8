"""Registration by shape probes (aoctl/control/shape_registration.py): a mirror whose tip/tilt is weak or comes
with coma registers the focal camera from the spot's stretch under astigmatism on defocused planes, coma
probes choosing which way up the camera is."""

import numpy as np
import pytest

from aoctl.control.registration import CanonicalFrames, RegistrationError
from aoctl.control.shape_registration import COMA_PROBE_ORDER, SHAPE_PROBE_ORDER, measure_by_shapes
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


def coma_probes(coma: float = 0.3, tilt_per_coma: float = 0.5) -> list[np.ndarray]:
    """Coma probes as a plate whose coma comes with tilt makes them: Noll 2 with Noll 8, Noll 3 with Noll 7."""
    out = []
    for j, sign in COMA_PROBE_ORDER:
        delta = np.zeros(15)
        delta[j] = sign * coma
        delta[{7: 1, 6: 2}[j]] = sign * tilt_per_coma * coma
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
    reg = measure_by_shapes(seen_by(cam), SHAPE, 0.0, coma_probes(), shape_probes(), SIGNS, DEFOCUS, 0.25)
    assert reg.method == "shapes" and reg.flipped == flip
    assert abs((reg.rotation_deg - turn + 180) % 360 - 180) < 1.0
    assert abs(reg.pixel_scale / scale - 1) < 0.03 and reg.asymmetry < 0.05 and reg.shear < 1e-9
    assert "by shape probes" in reg.summary()


def test_a_camera_turned_half_a_turn_is_told_from_an_aligned_one_by_the_coma_alone():
    # the astigmatism's stretch is the same either way up; the coma's flare is not, and needs no tilt at all
    for turn in (0.0, 180.0):
        cam = Camera(turn, False, 0.25, ABERRATION)
        pure = coma_probes(tilt_per_coma=0.0)
        reg = measure_by_shapes(seen_by(cam), SHAPE, 0.0, pure, shape_probes(), SIGNS, DEFOCUS, 0.25)
        assert abs((reg.rotation_deg - turn + 180) % 360 - 180) < 1.0


def test_frames_registered_by_shapes_map_a_mirrored_camera_pixel_for_pixel():
    cam = Camera(0.0, True, 0.25, ABERRATION)
    reg = measure_by_shapes(seen_by(cam), SHAPE, 0.0, coma_probes(), shape_probes(), SIGNS, DEFOCUS, 0.25)
    assert CanonicalFrames(reg, SHAPE, 0.25).exact


def test_a_spot_that_does_not_stretch_or_flare_is_refused_by_name():
    cam = Camera(aberration=ABERRATION)
    still = lambda delta: (cam.render(np.zeros(3)), np.pad(np.asarray(delta, float), (0, 15 - len(delta))))  # noqa: E731
    with pytest.raises(RegistrationError, match="see the mirror's shapes"):
        measure_by_shapes(still, SHAPE, 0.0, coma_probes(), shape_probes(), SIGNS, DEFOCUS, 0.25)

    def no_coma(delta):  # the astigmatism seen, the coma probes' shapes not
        made = np.pad(np.asarray(delta, float), (0, 15 - len(delta)))
        d = made.copy()
        d[6:8] = 0.0
        return cam.render(d), made

    with pytest.raises(RegistrationError, match="which way up"):
        measure_by_shapes(no_coma, SHAPE, 0.0, coma_probes(), shape_probes(), SIGNS, DEFOCUS, 0.25)


def test_a_stretch_that_is_no_turned_copy_of_the_models_is_refused():
    cam = Camera(aberration=ABERRATION)

    def skewed(delta):  # Noll 6 probes also make Noll 5: the response is sheared, as no camera turns it
        made = np.pad(np.asarray(delta, float), (0, 15 - len(delta)))
        d = made.copy()
        d[4] += 0.5 * d[5]
        return cam.render(d), made

    with pytest.raises(RegistrationError, match="not a turned copy"):
        measure_by_shapes(skewed, SHAPE, 0.0, coma_probes(), shape_probes(), SIGNS, DEFOCUS, 0.25)


@pytest.mark.slow  # ~1 min: an interaction matrix and a calibration of its own
def test_a_plate_whose_tilt_comes_with_coma_registers_by_shapes_and_calibrates_without_a_mount(tmp_path):
    """Bench variant weak-tilt-plate on the tests' bench, no mount, the focal camera mirrored, turned 120 deg
    and at 0.3 lambda F/D per pixel: the tilt probes carry coma, so the registration goes by shapes, finds
    the camera, and the calibration raises the true Strehl by its first update."""
    from aoctl.control.shape_registration import COUPLED_SHARE
    from sim.bimorph import BimorphSettings
    from sim.settings import FocalSettings
    from tests import bench_rig

    cfg = bench_rig.config(seed=4)
    cfg = cfg.model_copy(update={"sim": cfg.sim.model_copy(update={
        "mirror": BimorphSettings(plate="free", tilt_share=0.15),
        "focal": FocalSettings(flip_x=True, rotation_deg=120.0, pixel_scale=0.3),
    })})  # fmt: skip
    result = bench_rig.calibrated_afresh(cfg, tmp_path / "run")
    reg = result.registration
    assert reg.method == "shapes" and reg.companion_share > COUPLED_SHARE
    assert reg.flipped and abs((reg.rotation_deg - 120.0 + 180) % 360 - 180) < 2.0
    assert abs(reg.pixel_scale / 0.3 - 1) < 0.04
    assert result.iterations[0].true_strehl > result.initial_true_strehl + 0.2
