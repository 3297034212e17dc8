"""Synthetic data, augmentations, camera model, file format and preprocessing."""

import numpy as np
import pytest
import torch

from aoctl.core.errors import InputError
from aoctl.core.optics.camera import CameraModel
from calibration import augment as aug
from calibration.dataset import PhaseDiversitySet, load_npz, save_npz
from calibration.preprocess import background_level, centre_on_mass, intensity_to_amplitude
from calibration.protocol import radial_orders, sample_coefficients
from calibration.synthetic import SyntheticSpec, generate


def test_protocol_distribution():
    a = sample_coefficients(50, 4000, np.random.default_rng(0))
    assert np.all(a[:, :3] == 0)
    bound = 1.0 / radial_orders(50)[3:]
    assert np.all(np.abs(a[:, 3:]) <= bound)
    rms = np.sqrt((a[:, 3:] ** 2).sum(axis=1))
    assert 0 < rms.min() < 0.05 and 1.0 < rms.max() < 1.5  # spans about 0 to 1.3 waves


def test_generation_is_reproducible_and_made_on_the_fine_grid():
    spec = SyntheticSpec(n_modes=15, count=5, seed=4, pupil_pixels=256, size=64)
    d1, d2 = generate(spec), generate(spec, chunk=2)
    assert d1.images.shape == (5, 3, 64, 64) and d1.kind == "amplitude"
    assert np.allclose(d1.images, d2.images, atol=1e-6)
    assert np.array_equal(d1.coefficients, d2.coefficients)
    assert np.allclose(d1.images.max(axis=(-2, -1)), 1.0)
    assert d1.metadata["pupil_pixels"] == 256
    other = generate(spec.model_copy(update={"seed": 5}))
    assert not np.allclose(other.coefficients, d1.coefficients)


def test_camera_model_noise_bits_and_saturation():
    rng = np.random.default_rng(0)
    intensity = np.zeros((32, 32))
    intensity[10:14, 10:14] = 1.0
    cam = CameraModel(photons=1e4, bit_depth=12, read_noise=0.0, peak_fraction=0.5)
    frames = np.stack([cam.expose(intensity, rng) for _ in range(200)])
    assert frames.max() <= 4095 and np.all(frames == np.round(frames))
    mean = frames.mean(axis=0)[10:14, 10:14].mean()
    assert mean == pytest.approx(0.5 * 4095, rel=0.02)
    # photon noise: relative std of a pixel with 625 electrons is 1/sqrt(625) = 4 %
    rel = frames[:, 11, 11].std() / frames[:, 11, 11].mean()
    assert rel == pytest.approx(0.04, rel=0.25)
    hot = CameraModel(photons=1e4, bit_depth=8, peak_fraction=3.0).expose(intensity, rng)
    assert (hot == 255).sum() >= 16  # saturated


def test_camera_data_round_trip_through_preprocessing(tmp_path):
    # a frame wide enough that its border holds background only (the preprocessing's premise)
    spec = SyntheticSpec(
        n_modes=15,
        count=2,
        seed=1,
        pupil_pixels=256,
        size=128,
        camera=CameraModel(photons=1e6, bit_depth=16, background=20, read_noise=3),
    )
    d = generate(spec)
    assert d.kind == "intensity" and d.images.dtype == np.uint16
    clean = generate(spec.model_copy(update={"camera": None}))
    amps = d.amplitudes()
    for got, want in zip(amps.reshape(-1, 128, 128), clean.images.reshape(-1, 128, 128), strict=True):
        # preprocessing centres the spot on its centre of mass; rounding may differ by a pixel
        want = np.sqrt(centre_on_mass(want.astype(float) ** 2))
        want /= want.max()
        bright = want > 0.3
        errors = [
            np.abs(np.roll(got, (dy, dx), axis=(0, 1)) - want)[bright].max() for dy in (-1, 0, 1) for dx in (-1, 0, 1)
        ]
        assert min(errors) < 0.05
    p = save_npz(tmp_path / "cam.npz", d)
    back = load_npz(p)
    assert np.array_equal(back.images, d.images) and back.saturation == 65535


def test_augmentations():
    g = torch.Generator().manual_seed(0)
    x = torch.zeros(2, 3, 32, 32)
    x[..., 16, 16] = 1.0
    assert torch.equal(aug.augment(x, 0.0, g), x)  # strength 0 changes nothing
    y = aug.shift(x[0], torch.tensor([2.0, 0, 0]), torch.tensor([0.0, -3, 0.5]))
    assert y[0, 18, 16] == pytest.approx(1.0) and y[1, 16, 13] == pytest.approx(1.0)
    assert y[2, 16, 16] == pytest.approx(0.5) and y[2, 16, 17] == pytest.approx(0.5)
    b = aug.gaussian_blur(x[0], torch.tensor([0.5, 0.5, 0.5]))
    assert b.sum().item() == pytest.approx(3.0, rel=1e-5) and b.max() < 0.7
    q = aug.quantise_fp8(torch.linspace(0.5, 1.0, 101))
    assert len(torch.unique(q)) < 20 and torch.allclose(q, torch.linspace(0.5, 1.0, 101), atol=0.04)
    z = aug.augment(x.repeat(50, 1, 1, 1), 1.0, g)
    changed = (z != x.repeat(50, 1, 1, 1)).flatten(2).any(dim=2).float().mean()  # per image
    assert 0.8 < changed < 1.0  # 1 - 0.5^4 = 94 % of images see at least one transform
    assert torch.allclose(z.flatten(2).max(dim=2).values, torch.ones(1))
    with pytest.raises(ValueError):
        aug.augment(x, 1.5, g)


def test_preprocessing_steps():
    f = np.full((64, 64), 100.0)
    f[10:13, 40:43] += 900.0
    assert background_level(f) == 100.0
    c = centre_on_mass(np.clip(f - 100.0, 0, None))
    assert c[32, 32] == 900.0 and c.sum() == 9 * 900.0
    amp = intensity_to_amplitude(f)
    assert amp.max() == 1.0 and amp[32, 32] == 1.0 and amp[0, 0] == 0.0
    with pytest.raises(InputError, match="no signal"):
        intensity_to_amplitude(np.full((32, 32), 7.0))


@pytest.mark.parametrize(
    "fields,match",
    [
        ({"images": np.ones((3, 4, 4))}, "too small"),
        ({"images": np.ones((2, 3, 3, 32, 32))}, "shape"),
        ({"images": np.full((3, 32, 32), np.nan)}, "NaN"),
        ({"diversity": [0.0, 0.5]}, "2 diversity values for 3 planes"),
        ({"pixel_scale": -1.0}, "greater than 0"),
        ({"images": np.ones((0, 3, 32, 32))}, "empty"),
        ({"kind": "phase"}, "intensity"),
    ],
)
def test_the_file_model_refuses_bad_input(fields, match):
    base = {"images": np.ones((3, 32, 32)), "diversity": [-0.5, 0, 0.5], "pixel_scale": 0.25, **fields}
    with pytest.raises(ValueError, match=match):
        PhaseDiversitySet(**base)
