"""The tip/tilt mount: its limits, its simulated twin, its servo in the loop, registration with it, and the
daemon's saved matrices (aoctl/control/tiptilt.py, drivers/tiptilt.py)."""

import numpy as np
import pytest

from aoctl.config import Config
from aoctl.core.errors import InputError
from aoctl.daemon.state import StateStore
from aoctl.devices import open_devices
from aoctl.session import build_loop
from drivers.errors import DeviceDisconnected, OutOfRange
from drivers.tiptilt import TipTiltLimits, reach
from sim.bimorph import BimorphSettings
from tests import bench_rig

WAVES_PER_URAD, TURN_DEG = 0.004, 12.0  # sim.settings.MountSettings' defaults
# a bench with an interaction matrix of its own (10-20 s each): CI's slow set, so the README's command stays
# under 3 min
SLOW = pytest.mark.slow


def weak_tilt_config(**tiptilt) -> Config:
    """The rig's bench on a free plate that keeps 15 % of its tip/tilt (its coma comes with tilt), with a mount."""
    cfg = bench_rig.config(seed=3)
    return cfg.model_copy(
        update={
            "sim": cfg.sim.model_copy(update={"mirror": BimorphSettings(plate="free", tilt_share=0.15)}),
            "tiptilt": cfg.tiptilt.model_validate({"driver": "sim", **tiptilt}),
        }
    )


@pytest.fixture(scope="module")
def rig():
    cfg = weak_tilt_config()
    with open_devices(cfg) as dev:
        loop = build_loop(dev, cfg)
        loop.measure_interaction_matrix()
        loop.converge()
        yield dev, loop


def test_limits_refuse_and_clip():
    lim = TipTiltLimits(x_urad=(-100.0, 200.0), y_urad=(-50.0, 50.0))
    assert lim.refusal(np.array([0.0, 0.0])) is None
    assert "x 250.0 urad is outside" in lim.refusal(np.array([250.0, 0.0]))
    assert "two finite numbers" in lim.refusal(np.array([np.nan, 0.0]))
    assert np.allclose(lim.clip(np.array([300.0, -80.0])), [200.0, -50.0])
    assert reach(lim, np.zeros(2), np.array([1.0, 0.0])) == pytest.approx(200.0)
    assert reach(lim, np.zeros(2), np.array([1.0, -1.0])) == pytest.approx(50.0)  # y runs out first


@SLOW
def test_the_mount_refuses_a_position_beyond_its_limits_and_applies_nothing(rig):
    dev, _ = rig
    mount = dev.tiptilt
    before = mount.position()
    for bad in ([5000.0, 0.0], [0.0, -1001.0], [np.inf, 0.0]):
        with pytest.raises(OutOfRange):
            mount.move_to(np.array(bad))
    assert np.array_equal(mount.position(), before)
    assert np.array_equal(dev.bench.mount_urad, before)


@SLOW
def test_the_measured_interaction_finds_the_mounts_gain_and_turn(rig):
    """The mount's axes are turned 12 deg from the WFS's and make 0.004 waves per urad: measured through the
    WFS, not configured."""
    _, loop = rig
    t = np.deg2rad(TURN_DEG)
    expected = WAVES_PER_URAD * np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    measured = loop.tiptilt.tilt_per_urad(loop.modal_fit_matrix())
    assert np.abs(measured - expected).max() < 0.03 * WAVES_PER_URAD


@SLOW
def test_the_mount_makes_the_reference_tilt_and_the_mirror_spends_nothing_on_it(rig):
    """Half a wave of tip on a plate that makes little of it: the mount moves the beam, the mirror's volts stay
    where they were (what its plate would need is several times its stroke for that tilt)."""
    dev, loop = rig
    start_ref, start_v, start_pos = loop.reference.copy(), dev.channels.total().copy(), dev.tiptilt.position()
    try:
        ref = start_ref.copy()
        ref[1] += 0.5
        loop.set_reference(ref)
        loop.converge()
        # the mount nulls the slope error along its own two measured directions, which the model's pure tilt
        # matches to a few per cent on this coarse WFS (its edge lenslets): 0.487 waves made here
        made = loop.modal.coefficients(loop.measure())[1:3] - start_ref[1:3]
        assert made == pytest.approx([0.5, 0.0], abs=0.03)
        moved = dev.tiptilt.position() - start_pos
        t = np.deg2rad(TURN_DEG)  # the urad that make 0.5 waves along the WFS's x through the turned axes
        assert moved == pytest.approx(0.5 / WAVES_PER_URAD * np.array([np.cos(t), -np.sin(t)]), abs=8.0)
        assert np.abs(dev.channels.total() - start_v).max() < 5.0
    finally:
        loop.set_reference(start_ref)
        loop.converge()


@SLOW
def test_a_mount_at_its_limits_is_clipped_and_counted_never_driven_beyond(rig):
    dev, loop = rig
    start_ref = loop.reference.copy()
    before = loop.tiptilt.saturations
    try:
        ref = start_ref.copy()
        ref[2] += 5.0  # 1250 urad: beyond the +-1000 urad limits
        loop.set_reference(ref)
        for _ in range(10):
            loop.step()
            lo, hi = dev.tiptilt.limits.y_urad
            assert lo <= dev.bench.mount_urad[1] <= hi
        assert loop.tiptilt.saturations > before
        assert np.abs(dev.bench.mount_urad).max() == pytest.approx(1000.0, abs=1e-6)
    finally:
        loop.set_reference(start_ref)
        loop.converge()


@SLOW
def test_a_lost_mount_stops_the_step_with_a_device_error(rig):
    dev, loop = rig
    dev.bench.faults.unplugged.add("tiptilt")
    try:
        with pytest.raises(DeviceDisconnected, match="tip/tilt mount"):
            loop.step()
    finally:
        dev.bench.faults.unplugged.discard("tiptilt")
    loop.converge()


@SLOW
def test_without_its_interaction_the_mirror_holds_the_tilt():
    """A mount configured but not measured (a daemon restarted on older matrices): the loop runs as before it."""
    cfg = weak_tilt_config()
    with open_devices(cfg) as dev:
        loop = build_loop(dev, cfg)
        loop.tiptilt, servo = None, loop.tiptilt
        loop.measure_interaction_matrix()
        loop.tiptilt = servo
        assert not loop.mount_holds_tilt
        loop.converge()
        assert dev.tiptilt.moves == 0
        assert loop.stats.residual_rms_px < 0.2


def test_config_refuses_a_simulated_mount_beside_real_devices_and_names_unknown_drivers():
    from aoctl.devices import simulated_roles

    cfg = Config.model_validate({"tiptilt": {"driver": "sim"}})
    assert "tiptilt" in simulated_roles(cfg)
    with pytest.raises(InputError, match="no driver 'acme-tt'"):
        with open_devices(Config.model_validate({"tiptilt": {"driver": "acme-tt"}, "allow_simulated_with_real": True})):
            pass


def test_the_mounts_interaction_is_saved_with_the_matrices_and_checked_on_load(tmp_path):
    store = StateStore(tmp_path).load()
    d = np.random.default_rng(0).normal(size=(8, 3))
    mount = np.random.default_rng(1).normal(size=(8, 2))
    store.set_matrices(d, np.zeros((3, 8)), 3, None, mount)
    again = StateStore(tmp_path).load()
    assert np.array_equal(again.matrices.tiptilt, mount)
    store.set_matrices(d, np.zeros((3, 8)), 3)  # measured again without a mount: none kept
    assert StateStore(tmp_path).load().matrices.tiptilt is None
    np.savez(tmp_path / "matrices.npz", interaction=d, control=np.zeros((3, 8)), modes_kept=3, time=0.0,
             tiptilt=np.zeros((7, 2)))  # fmt: skip
    with pytest.raises(InputError, match="tip/tilt matrix"):
        StateStore(tmp_path).load()


@pytest.mark.slow  # two daemons and an interaction matrix (about 30 s on an idle 2-core machine)
def test_the_daemon_measures_saves_and_restores_the_mounts_interaction(tmp_path):
    from tests.daemon_rig import ThreadDaemon, write_config

    path = write_config(tmp_path, extra='\n[tiptilt]\ndriver = "sim"\n')
    d = ThreadDaemon(path)
    try:
        with d.client() as c:
            assert c.request("status")["tiptilt"]["measured"] is False
            assert c.wait_job(c.request("interaction.measure")["job"])["state"] == "done"
            status = c.request("status")["tiptilt"]
            assert status["measured"] is True and status["moves"] >= 5  # 2 axes x 2 signs, and back
            saved = d.system.state.matrices.tiptilt
            assert saved is not None and saved.shape == (d.system.loop.interaction.shape[0], 2)
    finally:
        d.stop()
    again = ThreadDaemon(path)  # a restart: the saved mount's interaction is the servo's again
    try:
        assert again.system.loop.mount_holds_tilt
        assert np.array_equal(again.system.loop.tiptilt.interaction, saved)
    finally:
        again.stop()


@pytest.mark.slow  # an interaction matrix, registration and two iterations (about 40 s on an idle 2-core machine)
def test_a_plate_without_tilt_of_its_own_registers_and_calibrates_with_the_mount(tmp_path):
    """A plate that keeps none of its own tip/tilt is refused registration by itself (tests/
    test_loop_calibration.py); with a mount the probes are the mount's, pure tilt: the mirrored camera and its
    0.25 lambda F/D per pixel are found, and the calibration raises the Strehl with the spot held by the mount."""
    from sim.settings import FocalSettings

    cfg = weak_tilt_config()
    cfg = cfg.model_copy(update={"sim": cfg.sim.model_copy(update={
        "mirror": BimorphSettings(plate="free", tilt_share=0.0), "focal": FocalSettings(flip_x=True),
    })})  # fmt: skip
    result = bench_rig.calibrated_afresh(cfg, tmp_path / "run")
    reg = result.registration
    assert reg.flipped and abs(reg.pixel_scale / 0.25 - 1) < 0.02 and abs(reg.rotation_deg) < 1.0
    assert reg.companion_share == 0.0  # pure tilt: the mount's
    assert result.tiptilt is not None and result.tiptilt.measured
    assert result.fitting_limit_held_strehl == result.fitting_limit_free_strehl  # the mount holds it at no cost
    assert max(r.true_strehl for r in result.iterations) > result.initial_true_strehl + 0.2
