"""Focal camera registration: a camera mirrored, turned or at another pixel scale is measured from
tip/tilt probes and its frames mapped into the mirror's frame (aoctl/control/registration.py)."""

import cv2
import numpy as np
import pytest

from aoctl.control.registration import (
    MAX_SHEAR,
    PROBE_WAVES,
    CanonicalFrames,
    FocalRegistration,
    RegistrationError,
    measure,
    spot_centre,
)
from tests.focal_rig import SHAPE, Camera

ABERRATION = np.r_[0, 0, 0, 0.05, -0.04, 0.03, 0.02, -0.03, 0.01, 0.0, 0.02, 0, 0, 0, 0]


@pytest.mark.parametrize(
    "turn, flip, scale",
    [(0.0, False, 0.25), (0.0, True, 0.25), (90.0, True, 0.25), (30.0, False, 0.25), (-12.0, True, 0.31)],
)
def test_flip_turn_and_pixel_scale_are_measured(turn, flip, scale):
    cam = Camera(turn, flip, scale, ABERRATION)
    reg = measure(cam.image, SHAPE, 0.0)
    assert reg.flipped == flip
    assert abs((reg.rotation_deg - turn + 180) % 360 - 180) < 0.5
    assert abs(reg.pixel_scale / scale - 1) < 0.01 and reg.asymmetry < 0.02 and reg.shear < 0.01


def test_a_mirrored_camera_is_mapped_pixel_for_pixel_onto_the_aligned_one():
    aligned, mirrored = Camera(aberration=ABERRATION), Camera(flip=True, aberration=ABERRATION)
    canonical = CanonicalFrames(measure(mirrored.image, SHAPE, 0.0), SHAPE, 0.25)
    assert canonical.exact
    want, got = aligned.render(np.zeros(3)), canonical(mirrored.render(np.zeros(3)))
    # the same image up to a whole-pixel shift (the canonical frame puts the spot on its centre)
    shift = np.round(spot_centre(got) - spot_centre(want)).astype(int)
    assert np.allclose(np.roll(want, tuple(shift), axis=(0, 1))[8:-8, 8:-8], got[8:-8, 8:-8], rtol=1e-5, atol=1e-3)


def test_a_turned_camera_at_another_scale_is_resampled_onto_the_aligned_one():
    aligned = Camera(aberration=ABERRATION)
    turned = Camera(turn_deg=30.0, pixel_scale=0.3, aberration=ABERRATION)
    canonical = CanonicalFrames(measure(turned.image, SHAPE, 0.0), SHAPE, 0.25)
    assert not canonical.exact
    want, got = aligned.render(np.zeros(3)), canonical(turned.render(np.zeros(3)))
    shift = spot_centre(want) - spot_centre(got)
    assert np.hypot(*shift) < 1.0  # the spot on the canonical centre, within a pixel of where it was
    moved = cv2.warpAffine(got, np.float32([[1, 0, shift[1]], [0, 1, shift[0]]]), SHAPE[::-1], flags=cv2.INTER_CUBIC)
    core = np.s_[44:84, 44:84]
    w, g = want[core] - want[core].mean(), moved[core] - moved[core].mean()
    assert np.sum(w * g) / np.sqrt(np.sum(w * w) * np.sum(g * g)) > 0.98
    assert abs(got.max() / want.max() - 1) < 0.1  # flux per canonical pixel kept through the resampling


def test_probes_that_do_not_move_the_spot_or_move_it_skewed_are_refused():
    still = Camera(aberration=ABERRATION)
    with pytest.raises(RegistrationError, match="did not move"):
        measure(lambda delta: (still.render(np.zeros(3)), delta[1:3]), SHAPE, 0.0)
    with pytest.raises(RegistrationError, match="WFS saw at most"):
        measure(lambda delta: (still.render(delta), np.zeros(2)), SHAPE, 0.0)

    def skewed(delta):
        d = delta.copy()
        d[2] += 0.5 * d[1]  # Noll 2 drags the spot along y too: not a rotation
        return still.render(d), delta[1:3]

    with pytest.raises(RegistrationError, match="shear"):
        measure(skewed, SHAPE, 0.0)


def test_a_changed_camera_is_noticed_against_the_last_registration():
    a = measure(Camera(aberration=ABERRATION).image, SHAPE, 0.0)
    assert a.differs_from(a) is None
    b = measure(Camera(turn_deg=5.0, flip=True, aberration=ABERRATION).image, SHAPE, 0.0)
    assert "mirrored" in b.differs_from(a) and "turned" in b.differs_from(a)
    assert FocalRegistration.model_validate_json(b.model_dump_json()) == b
    assert PROBE_WAVES * 4 / 0.25 < SHAPE[0] / 4  # the probes stay well inside the frame


def test_a_clipped_core_stays_marked_saturated_through_the_resampling():
    turned = Camera(turn_deg=30.0, aberration=ABERRATION)
    canonical = CanonicalFrames(measure(turned.image, SHAPE, 0.0), SHAPE, 0.25)
    raw = np.minimum(turned.render(np.zeros(3)) * 4, 4095.0)  # the core clipped at full scale
    out = canonical(raw, saturation=4095.0)
    assert (raw >= 4095).sum() > 4 and (out >= 4095).sum() >= (raw >= 4095).sum()
    unmarked = canonical(raw)  # without the level, interpolation leaves clipped pixels below it
    assert (unmarked >= 4095).sum() < (out >= 4095).sum()


def test_frames_are_mapped_by_the_similarity_nearest_the_probes_map():
    """Unequal axes from the mirror's tilt (the default bench measured 16.2 and 15.4 px per wave): a camera of
    square pixels is mapped by one scale and a rotation, pixel for pixel where that is the nominal one."""
    reg = FocalRegistration(
        px_per_wave=((16.16, 0.28), (-0.07, 15.38)), centre_px=(64.0, 64.0), frame_shape=(128, 128), asymmetry=0.02
    )
    assert 0.02 < reg.shear < MAX_SHEAR
    s = reg.similarity
    assert np.allclose(s @ s.T, np.eye(2) / reg.pixel_scale**2)  # a rotation times one scale
    assert CanonicalFrames(reg, (128, 128), 0.25).exact
    frame = np.random.default_rng(0).random((128, 128))
    assert np.array_equal(CanonicalFrames(reg, (128, 128), 0.25)(frame), frame.astype(np.float32))
