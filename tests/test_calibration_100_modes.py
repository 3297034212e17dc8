"""A calibration of 100 Noll modes: the loop's reference holds what the calibration corrects
([loop] reference_modes), and on a plate with electrodes enough the calibration reaches its fitting limit."""

import pytest

from aoctl.config import Config
from aoctl.core.errors import InputError
from aoctl.session import calibration_config


def test_a_calibration_of_more_modes_than_the_reference_names_the_setting_to_raise():
    config = Config.model_validate({"calibration": {"modes": 100}})
    with pytest.raises(InputError, match=r"holds \(45 Noll modes, \[loop\] reference_modes\).*raise reference_modes"):
        calibration_config(config)


def test_a_reference_of_more_modes_admits_the_calibration():
    config = Config.model_validate({"calibration": {"modes": 100}, "loop": {"reference_modes": 120}})
    assert calibration_config(config).calibration.modes == 100


def test_reference_modes_is_bounded():
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match="reference_modes"):
        Config.model_validate({"loop": {"reference_modes": 201}})


@pytest.mark.slow  # ~2 min: a 111-electrode plate's interaction matrix and two 100-mode reconstructions
def test_a_dense_plate_calibrates_100_modes_to_its_fitting_limit(tmp_path):
    """The bench variant dense-plate-100-modes (NCPA over Noll 4-100) on the full WFS, one frame per plane: the
    loop's reference holds 120 modes, and two iterations of the 100-mode hybrid bring the true Strehl within
    0.03 of the mirror's fitting limit."""
    from aoctl.devices import open_devices
    from aoctl.session import build_loop, build_reconstructor, focal_model_shape, run_calibration
    from sim.layouts import dense_plate_layout

    config = calibration_config(Config.model_validate({
        "mirror": {"layout": dense_plate_layout().model_dump()},
        "sim": {"seed": 3, "aberrations": {"ncpa_modes": 100, "drift_rms_waves": 0.0}},
        "loop": {"reference_modes": 120},
        "calibration": {"modes": 100, "iterations": 2, "frames_per_plane": 1, "run_root": str(tmp_path)},
    }))  # fmt: skip
    with open_devices(config) as devices:
        loop = build_loop(devices, config)
        assert loop.modal.n_modes == 120 and devices.mirror.n_electrodes == 111
        loop.measure_interaction_matrix()
        loop.converge()
        reconstruct = build_reconstructor(config, focal_model_shape(devices, config))
        result, _ = run_calibration(devices, loop, config, reconstruct)
    limit = result.fitting_limit_strehl
    assert result.initial_true_strehl < limit - 0.2
    assert result.iterations[-1].true_strehl > limit - 0.03
