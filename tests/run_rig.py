"""A calibration run directory as a calibration writes it, for the tests of what reads one (the report, the
web view)."""

import numpy as np
import torch

from aoctl.config import Config
from aoctl.control.calibrate import CalibrationResult, IterationResult, write_config
from aoctl.control.unseen import UnseenVolts
from aoctl.core.optics.imaging import PhaseDiversityModel

DIVERSITY = (-0.5, 0.0, 0.5)


def camera_frames(model, coefficients: np.ndarray, rng) -> np.ndarray:
    """(3, 2, 128, 128) camera-like frames: the planes' intensities in ADU, a bias and read noise."""
    c = torch.as_tensor(coefficients[None, :4], dtype=torch.float64)
    planes = model.intensity(c, list(DIVERSITY))[0].numpy()
    planes = 3000 * planes / planes[1].max() + 100.0
    return np.stack([planes + rng.normal(0, 2, planes.shape) for _ in range(2)], axis=1).astype(np.float32)


def run_dir(tmp_path, rejected: bool = True, with_final: bool = True):
    """A run directory as a calibration writes it: config.json, result.json, frames/ (3 iterations)."""
    rng = np.random.default_rng(0)
    model = PhaseDiversityModel(4, 128, (128, 128), 0.25)
    run = tmp_path / "run"
    (run / "frames").mkdir(parents=True)
    write_config(run, Config())
    start = np.zeros(45)
    start[3] = 0.15

    def save(name: str, defocus: float, strehl: float = np.nan, uncertainty: float = np.nan) -> None:
        c = np.zeros(4)
        c[3] = defocus
        np.savez(run / "frames" / f"{name}.npz", frames=camera_frames(model, c, rng), diversity=np.array(DIVERSITY),
                 strehl=strehl, strehl_uncertainty=uncertainty)  # fmt: skip

    save("iteration_00", 0.15)
    items = []
    for k, (strehl, defocus) in enumerate([(0.95, 0.03), (0.90, 0.05), (0.99, 0.01)], start=1):
        bad = rejected and k == 2
        ref = (start * (1 - 0.3 * k)).tolist()
        save(f"iteration_{k:02d}", defocus)
        if bad:
            save(f"iteration_{k:02d}_rejected_retry", 0.03)
        coeffs = np.zeros(25)
        coeffs[[3, 6]] = [defocus, -0.5 * defocus]
        items.append(IterationResult(
            iteration=k, strehl=0.95 if bad else strehl, residual_rms=defocus, coefficients=coeffs.tolist(),
            reference=ref, seconds=4.0, true_strehl=strehl - 0.003, rejected=bad,
            rejected_strehl=strehl if bad else None,
            plane_shift_px=[[0.5 * k, -1.25], [0.0, 0.0], [-0.5, 1.25 * k]], wander_px=0.8,
            unseen=UnseenVolts(modes=2, rms_v=0.5 * k, peak_v=k, command_peak_v=100.0 + k),
            unseen_room_strehl=0.012 if k == 3 else None,
        ))  # fmt: skip
    if with_final:
        save("final", 0.012, 0.985, 0.004)
    result = CalibrationResult(
        initial_strehl=0.5, initial_true_strehl=0.48, iterations=items, reference=items[2].reference,
        best_iteration=3, final_strehl=0.985 if with_final else None, final_true_strehl=0.984 if with_final else None,
        final_strehl_uncertainty=0.004 if with_final else None,
        run_dir=str(run), fitting_limit_strehl=0.992, fitting_limit_unlimited_strehl=0.994, truth_available=True,
        unseen_initial=UnseenVolts(modes=2, rms_v=80.0, peak_v=150.0, command_peak_v=180.0),
    )  # fmt: skip
    (run / "result.json").write_text(result.model_dump_json())
    return run
