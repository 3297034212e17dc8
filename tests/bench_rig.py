"""The coarse simulated bench the loop and calibration tests run on (a coarser lenslet array, more light,
no drift, two iterations of one frame per plane), for speed."""

import tempfile

from aoctl.config import Config
from aoctl.control.calibrate import CalibrationSettings
from aoctl.control.loop import LoopSettings
from drivers.safety_limits import SafetyLimits
from drivers.wfs_geometry import WfsGeometry
from sim.settings import AberrationSettings, BenchSettings, WfsSettings

PITCH = 272.0  # um: 18 lenslets across instead of 37
# every calibration on the rig keeps its last registration here, not in the checkout's runs/: a test's mirrored
# camera left there made the README's `aoctl calibrate` warn that the camera was "no longer mirrored"
RUN_ROOT = tempfile.mkdtemp(prefix="aoctl-test-runs-")


def config(seed=0, ncpa=0.15, **cal) -> Config:
    base = Config()
    return base.model_copy(
        update={
            "sim": BenchSettings(
                seed=seed,
                # 4x the light in 1/4 the spot area; 16 samples across the lenslet put its ghosts off the sensor
                wfs=WfsSettings(photons=1.2e6, samples_per_lenslet=16),
                aberrations=AberrationSettings(ncpa_rms_waves=ncpa, drift_rms_waves=0.0),
            ),
            "wfs": WfsGeometry(pitch_um=PITCH),
            "loop": LoopSettings(gain=0.6, max_steps=15),
            "mirror": base.mirror.model_copy(update={"safety": SafetyLimits(step_interval_s=0)}),
            "calibration": CalibrationSettings(**{"iterations": 2, "frames_per_plane": 1, "run_root": RUN_ROOT, **cal}),
        }
    )


def calibrated_afresh(cfg: Config, run_dir):
    """A calibration run on a bench of its own: interaction matrix, loop closed, then `cfg`'s iterations."""
    from aoctl.control.calibrate import Calibration
    from aoctl.devices import open_devices
    from aoctl.session import build_loop, build_reconstructor

    with open_devices(cfg) as dev:
        loop = build_loop(dev, cfg)
        loop.measure_interaction_matrix()
        loop.converge()
        cal = Calibration(loop, dev.focal_camera, build_reconstructor(cfg, (128, 128)), cfg.calibration,
                          run_dir, truth=dev.truth)  # fmt: skip
        return cal.run()
