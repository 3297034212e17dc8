"""The shipped network and the hybrid method: a real check of the shipped file on a fixed set."""

import numpy as np
import pytest
import torch

from aoctl.core.errors import InputError
from aoctl.core.optics.metrics import residual_rms
from calibration.hybrid import HybridOptions, HybridReconstructor, NetworkReconstructor
from calibration.lbfgs import LbfgsReconstructor
from calibration.network import NetworkMismatchError, TrainedNetwork, resolve_model_path, save_model
from calibration.protocol import sample_coefficients
from calibration.unet import UNet, UNetSpec

from .conftest import make_amplitudes

DIV = (-0.5, 0.0, 0.5)
# Fixed accuracy the shipped unet25 must reach on the fixed set below (residual RMS, waves): it
# measures 0.164 (net mean) and 1.3e-4 (hybrid median); an untrained network gives about 0.45.
# The shipped model's figures are in calibration/models/unet25.json and BENCHMARKS.md.
NET_MEAN_LIMIT = 0.20
HYBRID_MEDIAN_LIMIT = 1e-3


@pytest.fixture(scope="module")
def shipped():
    return TrainedNetwork(resolve_model_path(None, 25))


@pytest.fixture(scope="module")
def fixed_set():
    """12 protocol samples (seed 4242), made at 384 px across the pupil."""
    truth = sample_coefficients(25, 12, np.random.default_rng(4242))
    return truth, make_amplitudes(truth, diversity=DIV)


@pytest.fixture(scope="module")
def results(shipped, fixed_set):
    truth, amps = fixed_set
    lbfgs = LbfgsReconstructor(25)
    net = NetworkReconstructor(shipped, 25, 0.25).reconstruct_batch(amps, DIV)
    zero = lbfgs.reconstruct_batch(amps, DIV, "zero")
    hybrid = HybridReconstructor(shipped, lbfgs, 0.25).reconstruct_batch(amps, DIV)

    def residuals(rs):
        return np.array([residual_rms(r.coefficients, t) for r, t in zip(rs, truth, strict=True)])

    return {"net": residuals(net), "zero": residuals(zero), "hybrid": residuals(hybrid)}


def test_shipped_card_describes_the_experiment_configuration(shipped):
    card = shipped.card
    assert card.modes == 25 and card.pixel_scale == 0.25 and card.diversity == (-0.5, 0.0)
    assert card.network.size == 128 and card.samples_seen > 100_000 and card.wall_seconds > 0
    assert card.validation["val_rms_waves"] < 0.22


def test_shipped_network_beats_a_fixed_accuracy(results, fixed_set):
    truth, _ = fixed_set
    input_rms = np.sqrt((truth**2).sum(axis=1))
    assert results["net"].mean() < NET_MEAN_LIMIT < input_rms.mean()


def test_hybrid_beats_net_alone_and_lbfgs_from_zero(results):
    assert results["hybrid"].mean() < results["net"].mean()
    assert results["hybrid"].mean() < results["zero"].mean()
    assert np.median(results["hybrid"]) < HYBRID_MEDIAN_LIMIT


def test_hybrid_takes_planes_the_network_never_saw(shipped, fixed_set):
    """The network picks its two planes out of four; L-BFGS fits all four."""
    truth, _ = fixed_set
    planes = (-0.5, 0.0, 0.25, 0.5)
    amps = make_amplitudes(truth[:2], diversity=planes)
    rs = HybridReconstructor(shipped, LbfgsReconstructor(25), 0.25).reconstruct_batch(amps, planes)
    assert all(len(r.coefficients) == 25 for r in rs)
    assert np.median([residual_rms(r.coefficients, t) for r, t in zip(rs, truth[:2], strict=True)]) < 0.05


def test_fallback_starts_surround_the_guess(shipped):
    h = HybridReconstructor(shipped, LbfgsReconstructor(25), 0.25, HybridOptions(fallback_starts=5))
    guess = np.zeros(25)
    guess[3:] = 0.1
    starts = h.fallback_starts(guess, np.random.default_rng(0))
    assert starts.shape == (5, 25) and np.all(starts[0] == 0) and np.all(starts[:, :3] == 0)
    assert 0.0 < np.abs(starts[1:] - guess).mean() < 0.2


def test_mismatched_requests_are_refused(shipped):
    with pytest.raises(NetworkMismatchError, match="trained for 25 modes"):
        shipped.check(50, 0.25, (128, 128), DIV)
    with pytest.raises(NetworkMismatchError, match="0.25 lambda F/D"):
        shipped.check(25, 0.5, (128, 128), DIV)
    with pytest.raises(NetworkMismatchError, match="128 x 128"):
        shipped.check(25, 0.25, (64, 64), DIV)
    with pytest.raises(NetworkMismatchError, match="planes"):
        shipped.check(25, 0.25, (128, 128), (-1.0, 0.0, 1.0))
    assert shipped.check(25, 0.25, (128, 128), (0.5, 0.0, -0.5)) == [2, 1]


class Payload:
    """An object whose unpickling would run code; weights_only refuses it."""

    def __reduce__(self):
        return (print, ("code ran at load time",))


def test_files_that_could_run_code_or_do_not_match_are_refused(tmp_path, capsys):
    spec = UNetSpec(base_channels=2, size=32)
    path = save_model(UNet(spec), TrainedNetwork(resolve_model_path("unet25", 25)).card.model_copy(), tmp_path / "m")
    with pytest.raises(InputError, match="do not match the card"):
        TrainedNetwork(path)  # card says width 8, weights are width 2
    torch.save({"weights": Payload()}, tmp_path / "evil.pt")
    (tmp_path / "evil.json").write_text(path.with_suffix(".json").read_text())
    with pytest.raises(InputError, match="not a weights-only"):
        TrainedNetwork(tmp_path / "evil.pt")
    assert "code ran" not in capsys.readouterr().out
    (tmp_path / "m.json").write_text("{}")
    with pytest.raises(InputError, match="m.json"):
        TrainedNetwork(path)


@pytest.mark.slow  # seconds of work: the README's command stays under 3 min
def test_hybrid_on_camera_frames_matches_its_amplitude_accuracy(shipped, fixed_set):
    """The same 12 samples as 12-bit camera frames (1e6 photons, read noise, background)."""
    from aoctl.core.optics.camera import CameraModel
    from calibration.frames import prepare_frames
    from calibration.preprocess import intensity_to_amplitude

    truth, amps = fixed_set
    cam = CameraModel(photons=1e6, background=20.0, read_noise=3.0, bit_depth=12)
    frames = np.stack([cam.expose(a.astype(float) ** 2, np.random.default_rng(i)) for i, a in enumerate(amps)])
    prep = prepare_frames(frames.astype(np.uint16), 0.25)
    preview = np.stack([[intensity_to_amplitude(f) for f in s] for s in frames])
    data = type(prep.frames)(prep.frames.images, prep.frames.weights, preview)
    rs = HybridReconstructor(shipped, LbfgsReconstructor(25), 0.25).reconstruct_batch(data, DIV)
    res = np.array([residual_rms(r.coefficients, t) for r, t in zip(rs, truth, strict=True)])
    assert np.median(res) < 2e-3 and np.mean(res) < 1e-2, res
    assert all(r.fit is not None and r.shift_px is not None for r in rs)


@pytest.mark.slow
@pytest.mark.parametrize("modes", [50, 100])
def test_the_shipped_high_mode_networks_beat_zero_init_lbfgs_at_their_mode_count(modes):
    """8 protocol samples (seed 101 x modes, made at 384 px): the network's guess alone has a
    lower mean residual than L-BFGS from zero with the planes' pointing shared (which ends in
    wrong minima on the strong ones), and it loads with a card that serves its own mode count only."""
    network = TrainedNetwork(resolve_model_path(None, modes))
    assert network.card.modes == modes and network.card.samples_seen > 100_000
    with pytest.raises(NetworkMismatchError, match=f"trained for {modes} modes"):
        network.check(25, 0.25, (128, 128), DIV)
    truth = sample_coefficients(modes, 8, np.random.default_rng(101 * modes))
    amps = make_amplitudes(truth, diversity=DIV)
    net = NetworkReconstructor(network, modes, 0.25).reconstruct_batch(amps, DIV)
    zero = LbfgsReconstructor(modes, shared_shift=True).reconstruct_batch(amps, DIV, "zero")

    def mean_residual(rs):
        return np.mean([residual_rms(r.coefficients, t) for r, t in zip(rs, truth, strict=True)])

    assert mean_residual(net) < mean_residual(zero)


def test_a_given_guess_takes_the_networks_place(shipped, fixed_set):
    truth, amps = fixed_set
    hybrid = HybridReconstructor(shipped, LbfgsReconstructor(25), 0.25)
    rs = hybrid.reconstruct_batch(amps[:3], DIV, guess=truth[:3])
    assert all(
        r.stage == "lbfgs" and residual_rms(r.coefficients, t) < 1e-3 for r, t in zip(rs, truth[:3], strict=True)
    )
    with pytest.raises(ValueError, match=r"a guess must be \(3, 25\)"):
        hybrid.reconstruct_batch(amps[:3], DIV, guess=truth[:2])
