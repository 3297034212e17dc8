"""The closed loop and the NCPA calibration on the simulated bench (a coarser lenslet array, for speed)."""

import json
from dataclasses import replace

import numpy as np
import pytest

from aoctl.control.calibrate import Calibration, write_config
from aoctl.control.constrained_fit import constrained_lstsq
from aoctl.control.loop import ClosedLoop
from aoctl.control.planning import plan_change, realisable, tilt_probes
from aoctl.control.registration import MIN_PROBE_WAVES, PROBE_WAVES, probe_stroke
from aoctl.control.report import read_run
from aoctl.control.unseen import measure_unseen
from aoctl.core.errors import InputError
from aoctl.core.optics.zernike import fit_zernike
from aoctl.devices import open_devices
from aoctl.lock import FileLock
from aoctl.session import build_loop, build_reconstructor
from drivers.errors import DeviceTimeout
from sim.bimorph import BimorphSettings
from sim.settings import FocalSettings
from tests.bench_rig import calibrated_afresh, config


def seen_at_wfs(bench, n_modes: int) -> np.ndarray:
    """Noll coefficients (waves) of the wavefront the WFS sees, fitted to the simulator's own samples."""
    wfs_w = bench.wfs_wavefront()
    amp = bench.wfs.amplitude.astype(bool)
    x, y = bench.wfs.sample_x[amp], bench.wfs.sample_y[amp]
    return fit_zernike(wfs_w[amp][None, :, None], np.ones((len(x), 1), bool), n_modes, x[:, None], y[:, None])[0]


@pytest.fixture(scope="module")
def devices_and_loop():
    cfg = config()
    with open_devices(cfg) as dev:
        loop = build_loop(dev, cfg)
        loop.measure_interaction_matrix()
        yield cfg, dev, loop


@pytest.fixture
def rig(devices_and_loop):
    """The module's bench and closed loop, put back after each test whatever it did: faults cleared,
    the loop's settings as built, the reference at zero and the loop converged on it."""
    cfg, dev, loop = devices_and_loop
    settings = loop.config
    yield cfg, dev, loop
    faults = dev.bench.faults
    faults.camera_timeouts.clear()
    faults.saturate.clear()
    faults.mirror_naks_after = faults.mirror_disconnect_after = None
    loop.config = settings
    loop.set_reference(np.zeros(loop.modal.n_modes))
    loop.converge(40)


def true_interaction(cfg, bench, loop) -> tuple[np.ndarray, np.ndarray]:
    """The simulator's interaction matrix (2S, E) px per volt: each subaperture's mean gradient of the
    DM wavefront over its lenslet; and which rows are fully lit lenslets."""
    w = bench.wfs_geometry
    radius_um = w.beam_mm * 500
    y0, x0 = loop.wfs.sub.pupil_yx.T
    half = w.pitch_um / 2 / radius_um
    per_volt = bench._wavefront_per_volt
    lines = (np.arange(8) + 0.5) / 8 * 2 - 1  # 8 cuts across the lenslet: its mean gradient
    gx = np.mean([per_volt(x0 + half, y0 + t * half) - per_volt(x0 - half, y0 + t * half) for t in lines], 0)
    gy = np.mean([per_volt(x0 + t * half, y0 + half) - per_volt(x0 + t * half, y0 - half) for t in lines], 0)
    gx, gy = gx / (2 * half), gy / (2 * half)
    px_per_wave = 1.0 / cfg.wfs.waves_per_px_slope
    full = np.tile(np.hypot(np.abs(x0) + half, np.abs(y0) + half) < 1.0, 2)
    return np.concatenate([gy.T, gx.T]) * px_per_wave, full


def test_interaction_matrix_matches_the_true_gradients(rig):
    cfg, dev, loop = rig
    true, full = true_interaction(cfg, dev.bench, loop)
    measured = loop.interaction[full]
    true = true[full]
    # per electrode: gain within 5 % and shape (correlation) above 0.95 where the electrode
    # moves the spots at least as much as the median one; the rim electrodes beyond the aperture
    # barely do, and there single push-pull frames of 20 V are dominated by centroid noise
    gain = np.einsum("se,se->e", measured, true) / np.einsum("se,se->e", true, true)
    corr = np.array([np.corrcoef(measured[:, e], true[:, e])[0, 1] for e in range(true.shape[1])])
    strong = np.linalg.norm(true, axis=0) >= np.median(np.linalg.norm(true, axis=0))
    assert np.all(np.abs(gain[strong] - 1) < 0.05) and np.all(corr[strong] > 0.95)
    assert abs(np.median(gain) - 1) < 0.02 and np.all(corr > 0.7)


@pytest.mark.slow  # ~5-9 s: the README's test command stays under 3 minutes
def test_the_modal_pokes_measure_the_weak_mirror_modes(rig):
    """The loop's weakest controlled modes (the most volts per slope) measured by the modal pass with less
    noise than single-electrode pokes give them (on this coarse bench they are not weak enough for much
    less), consistent with them within the zonal noise, strong and weak modes alike.  Both measured at the same mirror
    state (the spots' response depends on it: 25 % for this bench's strongest mode from 0 V to converged)."""
    cfg, dev, loop = rig
    settings, saved = loop.config, (loop.interaction.copy(), loop.interaction_noise.copy())

    def measured(modal_pokes: bool) -> tuple[np.ndarray, np.ndarray, int]:
        loop.config = settings.model_copy(update={"modal_pokes": modal_pokes})
        matrix = loop.measure_interaction_matrix().copy()
        return matrix, loop.interaction_noise.copy(), loop.control.modes_kept

    try:
        modal, noise, kept = measured(True)
        zonal, zonal_noise, _ = measured(False)
    finally:
        loop.config = settings
        loop.interaction, loop.interaction_noise = saved
        loop.update_control()
    vt = np.linalg.svd(modal, full_matrices=False)[2]
    weak, strong = vt[kept - 4 : kept], vt[:6]
    along = lambda m, v: np.linalg.norm(m @ v.T, axis=0)  # noqa: E731 - per mode
    assert np.all(along(noise, weak) < 0.7 * along(zonal_noise, weak))
    assert np.all(along(modal - zonal, weak) < 3 * along(zonal_noise, weak))  # the same modes, less noise
    assert np.all(along(modal - zonal, strong) < 3 * along(zonal_noise, strong))


def plate_null(bench) -> np.ndarray:
    """The voltage pattern (unit norm) with no optical effect on the simulator's plate: the curvature
    electrode against the sum of the segments (their charges cover the same disc)."""
    f = bench._focal_dm[:, bench.pupil.mask].T
    _, s, vt = np.linalg.svd(f, full_matrices=False)
    assert s[-1] < 1e-6 * s[0]  # a true null of this plate
    return vt[-1]


@pytest.mark.slow  # ~5-9 s: the README's test command stays under 3 minutes
def test_no_mode_within_the_matrix_noise_is_integrated(rig):
    """Even with no relative threshold at all, the interaction matrix's own noise (two passes) drops the
    plate's null pattern, and repeated convergences on changing references do not wind it up; without
    the noise floor the same loop integrates it towards the limits."""
    cfg, dev, loop = rig
    settings, noise = loop.config, loop.interaction_noise
    null = plate_null(dev.bench)

    def null_volts_over_convergences() -> float:
        rng = np.random.default_rng(5)
        worst = 0.0
        for _ in range(4):
            ref = np.zeros(loop.modal.n_modes)
            ref[3:25] = rng.normal(0, 0.03, 22)
            loop.set_reference(ref)
            loop.converge(15)
            worst = max(worst, abs(float(null @ dev.channels.get("loop"))))
        return worst

    try:
        loop.config = settings.model_copy(update={"svd_threshold": 0.0})
        loop.update_control()
        c = loop.control
        kept = np.linalg.svd(np.nan_to_num(loop.interaction), full_matrices=False)[2][: c.modes_kept]
        assert c.noise_floor > 0 and c.modes_kept < loop.interaction.shape[1] and np.linalg.norm(kept @ null) < 0.3
        assert loop.noise_note() is None  # a pattern with no optical effect is no mode lost to noise
        assert null_volts_over_convergences() < 40.0
        loop.interaction_noise = 10 * noise  # a WFS this much noisier loses real modes, and says so
        loop.update_control()
        assert loop.control.dropped_for_noise >= 1 and "poke_averages" in loop.noise_note()
        loop.interaction_noise = None  # no floor: the null is kept and integrated
        loop.update_control()
        assert loop.control.modes_kept == loop.interaction.shape[1]
        assert null_volts_over_convergences() > 100.0
    finally:
        loop.config, loop.interaction_noise = settings, noise
        loop.update_control()


def test_volts_another_channel_puts_on_the_unseen_modes_go_back_to_rest(rig):
    """150 V of the plate's null pattern on the flat channel (a flat file made elsewhere) is stroke the
    sensors never see: the running loop takes it back to rest, and the focus does not change."""
    cfg, dev, loop = rig
    null = plate_null(dev.bench)
    loop.converge(20)
    before = dev.bench.true_strehl()
    limits = dev.channels.mirror.command_limits
    assert measure_unseen(loop.control.dropped, dev.channels.total(), limits).peak_v < 5.0
    loop_volts = dev.channels.get("loop").copy()
    try:
        dev.channels.set("flat", 150.0 * null)
        for _ in range(40):  # the loop running on (converge may stop sooner: nothing it sees has changed)
            loop.step()
        total = dev.channels.total()
        share = float(np.sum((loop.control.dropped @ null) ** 2))  # of the null in the modes the loop knows unseen
        assert share > 0.5 and abs(float(null @ total)) < 150.0 * (1 - share) + 5.0, (share, float(null @ total))
        seen = measure_unseen(loop.control.dropped, total, limits)
        assert seen.modes == len(loop.control.dropped) and seen.peak_v < 3.0, seen
        assert abs(dev.bench.true_strehl() - before) < 0.01
    finally:
        # the loop's counter-volts go with the flat channel's pattern: the module's bench as it was before
        dev.channels.set("flat", np.zeros(len(null)))
        dev.channels.set("loop", loop_volts)
        loop.converge(20)


@pytest.mark.slow  # a loop run to the limits on the bench: the README's command stays under 3 min
def test_a_loop_parked_at_the_limits_is_reported_and_clears(rig):
    _, dev, loop = rig
    assert not loop.parked()
    far = np.zeros(loop.modal.n_modes)
    far[36] = 0.3  # Noll 37: within what the WFS measures, beyond what the mirror makes
    assert loop.out_of_range(far) is None
    loop.set_reference(far)
    for _ in range(60):  # the loop running on, as the daemon runs it (at 30 steps it may still be gaining)
        loop.step()
    assert loop.stats.saturated_run >= 10 and loop.parked(), loop.stats.history[-12:]
    loop.set_reference(np.zeros(loop.modal.n_modes))
    loop.converge(30)
    assert not loop.parked()
    blind = np.zeros(loop.modal.n_modes)
    blind[10] = 2.0  # 2 waves of spherical: spots beyond their windows, where the loop would run away
    assert "centroid window" in loop.out_of_range(blind)


def test_loop_converges_to_a_given_reference(rig):
    _, dev, loop = rig
    target = np.zeros(25)
    target[[3, 5, 8]] = [0.1, -0.05, 0.04]
    loop.set_reference(target)
    loop.converge(40)
    seen = seen_at_wfs(dev.bench, 10)
    assert np.abs(seen[3:10] - target[3:10]).max() < 0.02


@pytest.mark.slow
def test_calibration_raises_the_strehl_and_reports_it(rig, tmp_path):
    cfg, dev, loop = rig
    loop.converge(40)
    cal = Calibration(loop, dev.focal_camera, build_reconstructor(cfg, (128, 128)), cfg.calibration,
                      tmp_path / "run", truth=dev.truth)  # fmt: skip
    result = cal.run()
    last = result.iterations[-1]
    assert result.initial_true_strehl < 0.6 < last.true_strehl
    assert np.abs(result.reference[1:3]).max() < 0.01  # hold_pointing: the focal spot stays where it was
    assert abs(last.strehl - last.true_strehl) < 0.03
    saved = json.loads((tmp_path / "run" / "result.json").read_text())
    assert saved["iterations"][-1]["strehl"] == last.strehl
    lines = (tmp_path / "run" / "iterations.jsonl").read_text().splitlines()
    assert [json.loads(x)["iteration"] for x in lines] == [1, 2]
    with np.load(tmp_path / "run" / "frames" / "iteration_02.npz") as saved_frames:
        assert saved_frames["long_frames"].shape == saved_frames["frames"].shape[1:]
        assert saved_frames["long_exposure_s"] > saved_frames["exposures_s"][1]


def test_fault_mid_calibration_restores_the_reference(rig, tmp_path):
    cfg, dev, loop = rig
    before = np.zeros(25)
    before[4] = 0.02
    loop.set_reference(before)
    cal = Calibration(loop, dev.focal_camera, build_reconstructor(cfg, (128, 128)), cfg.calibration,
                      tmp_path / "run", truth=dev.truth)  # fmt: skip
    dev.bench.faults.camera_timeout("focal", frames=1)
    grabs = {"n": 0}
    original = dev.focal_camera.grab

    def flaky(*a, **k):  # the 5th focal frame (second plane of the first acquisition) times out
        grabs["n"] += 1
        if grabs["n"] == 5:
            raise DeviceTimeout("injected")
        return original(*a, **k)

    dev.bench.faults.camera_timeouts.clear()
    dev.focal_camera.grab = flaky
    try:
        with pytest.raises(DeviceTimeout):
            cal.run()
    finally:
        del dev.focal_camera.grab
    assert np.array_equal(loop.reference[:25], before) and not loop.reference[25:].any()


@pytest.mark.slow
def test_zero_ncpa_calibration_keeps_the_strehl(rig, tmp_path):
    cfg, dev, loop = rig
    bench = dev.bench
    ncpa = bench.ncpa.copy()
    bench.ncpa[:] = 0.0  # the simulator's truth: no NCPA on this run
    try:
        loop.set_reference(np.zeros(25))
        loop.converge(40)
        cal = Calibration(loop, dev.focal_camera, build_reconstructor(cfg, (128, 128)), cfg.calibration,
                          tmp_path / "run", truth=bench)  # fmt: skip
        result = cal.run()
    finally:
        bench.ncpa[:] = ncpa
    assert min(r.true_strehl for r in result.iterations) > result.initial_true_strehl - 0.01
    # near the diffraction limit the halo is faint: the long exposure keeps it in the estimate
    for r in result.iterations:
        assert abs(r.strehl - r.true_strehl) < 0.01


def test_devices_close_to_the_safe_state():
    cfg = config()
    with open_devices(cfg) as dev:
        dev.channels.set("loop", np.full(dev.mirror.n_electrodes, 30.0))
        bench = dev.bench
    assert np.allclose(bench.volts, 0.0)


def test_one_file_lock_per_holder(tmp_path):
    lock = tmp_path / "daemon.lock"
    with FileLock(lock, "serves this state directory"):
        with pytest.raises(InputError, match="another aoctl process .* serves this state directory"):
            FileLock(lock, "serves this state directory").acquire()
    with FileLock(lock, "serves this state directory"):
        pass


def test_simulated_benches_share_nothing_physical_and_open_side_by_side():
    """Only physical devices are claimed: a simulated daemon never keeps a simulated calibration out."""
    with open_devices(config()) as first, open_devices(config()) as second:
        first.channels.set("loop", np.full(first.mirror.n_electrodes, 10.0))
        second.channels.set("loop", np.full(second.mirror.n_electrodes, -10.0))
        assert np.allclose(first.bench.volts, 10.0) and np.allclose(second.bench.volts, -10.0)


@pytest.mark.slow
def test_auto_exposure_brings_every_plane_near_the_target_peak(rig, tmp_path):
    cfg, dev, loop = rig
    cam = dev.focal_camera
    full = 2**cam.bit_depth - 1
    for start_s in (1e-5, 0.5):  # far too dim, and saturated
        cam.configure(exposure_s=start_s)
        cal = Calibration(loop, cam, lambda data: None, cfg.calibration, tmp_path / "run", truth=dev.truth)
        acq = cal.acquire(np.zeros(25))
        peaks = acq.frames.max(axis=(1, 2, 3))
        assert np.all(peaks < full) and np.all(peaks > 0.4 * full), (start_s, peaks)
        assert len(set(np.round(acq.exposures_s, 9))) > 1  # each plane has its own exposure
    manual = cfg.calibration.model_copy(update={"auto_exposure": False})
    cam.configure(exposure_s=1e-5)
    acq = Calibration(loop, cam, lambda data: None, manual, tmp_path / "run", truth=dev.truth).acquire(np.zeros(25))
    assert np.all(acq.exposures_s == 1e-5) and acq.frames.max() < 0.1 * full
    cam.configure(exposure_s=1e-3)


def test_fitting_limit_within_the_safety_limits(rig):
    _, dev, _ = rig
    b, mirror = dev.bench, dev.mirror
    free_v, free = b.fitting_limit()
    v, limited = b.fitting_limit(limits=mirror.limits, neighbours=mirror.neighbours)
    assert mirror.limits.violations(v, mirror.neighbours) is None
    assert limited <= free + 1e-6
    tight = mirror.limits.model_copy(update={"max_neighbour_delta_v": 20.0, "min_v": -50.0, "max_v": 50.0})
    v_tight, tighter = b.fitting_limit(limits=tight, neighbours=mirror.neighbours)
    assert tight.violations(v_tight, mirror.neighbours) is None and tighter < limited


def test_fitting_limit_with_the_pointing_free_spends_no_volts_on_tip_and_tilt(rig):
    _, dev, _ = rig
    b, mirror = dev.bench, dev.mirror
    _, before = b.fitting_limit(limits=mirror.limits, neighbours=mirror.neighbours)
    _, held = b.fitting_limit(limits=mirror.limits, neighbours=mirror.neighbours, hold_pointing=True)
    saved = b.ncpa.copy()
    try:
        b.ncpa[1:3] += [3.0, -2.0]  # waves of tip and tilt: they move the spot, they cost no Strehl
        _, after = b.fitting_limit(limits=mirror.limits, neighbours=mirror.neighbours)
        _, held_after = b.fitting_limit(limits=mirror.limits, neighbours=mirror.neighbours, hold_pointing=True)
    finally:
        b.ncpa[:] = saved
    assert abs(after - before) < 2e-3
    assert held <= before + 1e-3 and held_after < held - 0.1  # holding the spot there costs the volts


@pytest.mark.slow  # a loop run to the limits on the bench: the README's command stays under 3 min
def test_a_saturated_loop_settles_near_the_best_command_within_the_limits(rig):
    """A reference beyond the limits: the loop holds a command within them whose slope error is near
    the least the limits allow (clipping each command instead would let it wander along them)."""
    _, dev, loop = rig
    mirror = dev.mirror
    beyond = np.zeros(25)
    beyond[[10, 11]] = [0.8, -0.8]  # spherical and astigmatism beyond the neighbour limits
    loop.set_reference(np.zeros(25))
    loop.converge(40)
    saturations = loop.stats.saturations
    loop.set_reference(beyond)
    loop.converge(60)
    assert loop.stats.saturations > saturations
    now = dev.channels.total()
    assert mirror.limits.violations(now, mirror.neighbours) is None
    errors = []
    for _ in range(4):
        slopes, valid = loop.measure().stacked()
        errors.append(np.where(valid, slopes - loop.reference_slopes(), 0.0))
    error = np.mean(errors, axis=0)
    d = np.nan_to_num(loop.interaction)
    best = constrained_lstsq(d, d @ now - error, mirror.limits, mirror.neighbours, start=now)
    least = np.sum((d @ (best - now) + error) ** 2)
    assert np.sum(error**2) < 1.5 * least


def test_modal_control_drives_the_corrected_modes_to_the_reference(rig):
    cfg, dev, loop = rig
    modal_cfg = cfg.loop.model_copy(update={"control": "modal", "modal_modes": 25})
    modal = ClosedLoop(dev.channels, dev.wfs_camera, loop.wfs, loop.modal, modal_cfg)
    modal.interaction = loop.interaction
    modal.update_control()
    assert modal.control.matrix.shape == loop.control.matrix.shape
    target = np.zeros(25)
    target[[3, 5, 8]] = [0.1, -0.05, 0.04]
    modal.set_reference(target)
    modal.converge(40)
    seen = seen_at_wfs(dev.bench, 10)
    assert np.abs(seen[3:10] - target[3:10]).max() < 0.02
    dev.channels.clear("loop")


@pytest.mark.slow
def test_an_update_that_lowers_the_strehl_is_undone(rig, tmp_path):
    cfg, dev, loop = rig
    loop.set_reference(np.zeros(25))
    loop.converge(40)
    good = build_reconstructor(cfg, (128, 128))
    calls = {"n": 0}

    def sometimes_wrong(data):
        calls["n"] += 1
        estimate = good(data)
        coefficients = estimate.coefficients.copy()
        if calls["n"] == 2:  # the estimate made after iteration 1: badly wrong
            coefficients[6] += 0.3
        return replace(estimate, coefficients=coefficients)

    settings = cfg.calibration.model_copy(update={"iterations": 3})
    cal = Calibration(loop, dev.focal_camera, sometimes_wrong, settings, tmp_path / "run", truth=dev.truth)
    result = cal.run()
    it = result.iterations
    assert [r.rejected for r in it] == [False, True, False]
    assert it[1].reference == it[0].reference  # back to the best one
    assert it[1].true_strehl > it[0].true_strehl - 0.02  # and measured there again
    assert (tmp_path / "run" / "frames" / "iteration_02_rejected_retry.npz").exists()
    assert it[1].rejected_strehl < max(it[0].strehl, result.initial_strehl) - settings.reject_worse
    write_config(tmp_path / "run", cfg)
    record = read_run(tmp_path / "run")  # the report's panels, each named for what it is
    assert [p.label for p in record.panels] == [
        "start", "iteration 1", "iteration 2, rejected", "iteration 2, best again", "iteration 3",
        f"final: iteration {result.best_iteration}'s reference",
    ]  # fmt: skip
    assert record.panels[-1].strehl == result.final_strehl
    assert [p.strehl for p in record.panels][2:4] == [it[1].rejected_strehl, it[1].strehl]


@pytest.mark.slow  # a loop run to the limits on the bench: the README's command stays under 3 min
def test_realisable_changes_stay_within_what_the_mirror_can_make(rig):
    _, dev, loop = rig
    loop.set_reference(np.zeros(25))
    loop.converge(40)
    small = np.zeros(25)
    small[4] = 0.02  # 0.02 waves of Z5: well within reach, made as asked
    out = realisable(loop, small, 25)
    assert abs(out[4] - 0.02) < 0.002 and np.abs(np.delete(out[3:25], 1)).max() < 0.003
    moderate = np.zeros(25)
    moderate[10] = 0.5  # half a wave of spherical: within reach, and the loop gets there unsaturated
    out = realisable(loop, moderate, 25)
    assert abs(out[10] - 0.5) < 0.05
    before = seen_at_wfs(dev.bench, 25)
    loop.set_reference(out)
    loop.converge(40)
    made = seen_at_wfs(dev.bench, 25) - before
    assert dev.mirror.limits.violations(dev.channels.total(), dev.mirror.neighbours) is None
    assert loop.stats.residual_rms_px < 0.3 and abs(made[10] - out[10]) < 0.05 * out[10]
    huge = np.zeros(25)
    huge[10] = 10.0  # far beyond the limits: cut to what the mirror can make
    assert realisable(loop, huge, 25)[10] < 5.0


def test_the_loop_makes_the_realisable_change_even_at_the_limits(rig):
    """A change beyond reach is cut to what the mirror makes within its limits; the loop, given the
    reference moved by it, makes that change at the WFS (it lands where the plan did)."""
    _, dev, loop = rig
    loop.set_reference(np.zeros(25))
    loop.converge(40)
    before = seen_at_wfs(dev.bench, 25)
    ask = np.zeros(25)
    ask[[10, 11, 12]] = [0.8, -0.8, 0.6]
    out = realisable(loop, ask, 25)
    assert np.abs(out[3:25] - ask[3:25]).max() > 0.05  # cut: beyond the limits
    loop.set_reference(out)
    loop.converge(60)
    made = seen_at_wfs(dev.bench, 25) - before
    assert dev.mirror.limits.violations(dev.channels.total(), dev.mirror.neighbours) is None
    assert np.sqrt(np.sum((made[3:25] - out[3:25]) ** 2)) < 0.12 * np.sqrt(np.sum(out[3:25] ** 2))  # clipped: 0.15


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2])
def test_calibration_raises_the_strehl_on_other_seeds(seed, tmp_path):
    result = calibrated_afresh(config(seed=seed, ncpa=0.25), tmp_path / "run")
    best = max(r.true_strehl for r in result.iterations)
    assert result.initial_true_strehl < 0.5 and best > 0.9
    assert best > result.fitting_limit_strehl - 0.05
    check = result.diversity_check  # the DM makes the diversity as asked (within 0.1 % on the default bench)
    assert check is not None and check.within_tolerance
    assert not any(w.startswith("diversity at the focal camera") for w in result.warnings)


@pytest.mark.slow
def test_a_focal_path_that_sees_the_mirror_scaled_is_told(tmp_path):
    """Through a stop 0.9 of the WFS beam the focal camera sees the mirror's tilt at 0.9 and its defocus at
    0.81 of what the WFS sees.  The model (the WFS's pupil) leaves 12-22 % of these frames unexplained, where
    a diversity read from its rendering is off either way (1.044 x behind the same stop on the full bench,
    docs/decisions.md): the check waits for a fit that explains the planes, and at the end says it found none
    and what that points to, a stop in the focal path among them; no reading is claimed."""
    base = config(seed=3, iterations=1)
    cfg = base.model_copy(update={"sim": base.sim.model_copy(update={"focal": FocalSettings(mirror_scale=0.9)})})
    result = calibrated_afresh(cfg, tmp_path / "run")
    assert result.diversity_check is None
    assert any("the diversity was not checked" in w and "a stop in the focal path" in w for w in result.warnings)
    assert not any(w.startswith("diversity at the focal camera") for w in result.warnings)
    assert not any("the mirror did not make the diversity" in w for w in result.warnings)


@pytest.mark.slow  # ~1 min: an interaction matrix and a calibration of its own
def test_a_mirror_without_tilt_stroke_registers_by_shapes_and_calibrates(tmp_path):
    """A plate that keeps none of its own tip/tilt: the plan says so before any tilt probe, and the registration
    goes by shapes (astigmatism and coma, which it makes), finds the aligned camera, and the calibration raises
    the Strehl with its first update."""
    cfg = config()
    cfg = cfg.model_copy(update={"sim": cfg.sim.model_copy(update={"mirror": BimorphSettings(tilt_share=0.0)})})
    with open_devices(cfg) as dev:
        loop = build_loop(dev, cfg)
        loop.measure_interaction_matrix()
        loop.converge()
        assert np.abs(probe_stroke(tilt_probes(loop, loop.reference, 25, PROBE_WAVES))).max() < MIN_PROBE_WAVES
        cal = Calibration(loop, dev.focal_camera, build_reconstructor(cfg, (128, 128)), cfg.calibration,
                          tmp_path / "run", truth=dev.truth)  # fmt: skip
        result = cal.run()
    reg = result.registration
    assert reg.method == "shapes" and not reg.flipped and abs(reg.rotation_deg) < 1.0
    assert abs(reg.pixel_scale / 0.25 - 1) < 0.03
    assert result.iterations[0].true_strehl > result.initial_true_strehl + 0.2


def test_the_tilt_probes_are_what_the_mirror_makes(rig):
    _, dev, loop = rig
    probes = tilt_probes(loop, loop.reference, 25, PROBE_WAVES)
    assert np.allclose(probe_stroke(probes), PROBE_WAVES, rtol=0.02)  # the tests' plate makes them as asked
    assert max(np.abs(p[3:]).max() for p in probes) < 0.02  # and pure
    assert probe_stroke(probes).min() > 0.95 * PROBE_WAVES


@pytest.mark.slow  # an interaction matrix of its own
def test_a_pointing_budget_buys_what_holding_the_spot_costs_on_a_plate_whose_tilt_comes_with_coma():
    cfg = config()
    weak = BimorphSettings(plate="free", tilt_share=0.15)
    cfg = cfg.model_copy(update={"sim": cfg.sim.model_copy(update={"mirror": weak})})
    with open_devices(cfg) as dev:
        loop = build_loop(dev, cfg)
        loop.measure_interaction_matrix()
        loop.converge()
        ask = np.zeros(25)
        ask[[6, 7]] = [0.15, -0.1]  # coma, which this plate makes only with tilt
        start = loop.reference[1:3].copy()
        held = plan_change(loop, ask, 25, pointing=start)
        budget = 0.25 / 4  # 0.25 lambda/D in waves of Noll 2, 3
        loose = plan_change(loop, ask, 25, pointing=start, budget_waves=budget)
        free = plan_change(loop, ask, 25)
        # held: tilt weighs like any mode in the plan's least squares, so 0.02 waves (0.08 lambda/D) are left
        assert np.linalg.norm(held.change[1:3]) < 0.03 and held.pointing_cost_strehl > 0.01
        assert np.linalg.norm(free.change[1:3]) > budget  # left free, the spot would move further
        assert np.linalg.norm(loose.change[1:3]) <= budget * 1.05
        assert loose.pointing_cost_strehl < 0.1 * held.pointing_cost_strehl
        assert free.pointing_cost_strehl is None
