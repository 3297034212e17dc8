"""[process]: process-wide settings applied by the entry points and put back after."""

import logging
import os
import signal
import sys
import threading
import time

import pytest
import torch

from aoctl.config import load_config
from aoctl.core.errors import InputError
from aoctl.process import ProcessSettings, adopt_in_thread, applied


def test_applied_sets_and_restores_threads_switch_interval_and_signal_handlers():
    threads, interval = torch.get_num_threads(), sys.getswitchinterval()
    term, intr = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    wanted = 2 if threads != 2 else 1
    with applied(ProcessSettings(torch_threads=wanted, switch_interval_s=0.002)):
        assert torch.get_num_threads() == wanted
        assert sys.getswitchinterval() == pytest.approx(0.002)
        if term in (signal.SIG_DFL, None):  # pytest leaves SIGTERM at its default
            assert signal.getsignal(signal.SIGTERM) is not term
    assert torch.get_num_threads() == threads and sys.getswitchinterval() == pytest.approx(interval)
    assert (signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)) == (term, intr)


def _blas_threads() -> list[int]:
    from threadpoolctl import threadpool_info

    return [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]


def test_applied_limits_numpys_blas_threads_and_restores_them():
    import numpy  # noqa: F401 - loads the BLAS library threadpoolctl finds

    before = _blas_threads()
    assert before, "numpy's BLAS not found"
    with applied(ProcessSettings(blas_threads=1), safe_mirror_on_signals=False):
        assert _blas_threads() == [1] * len(before)
    assert _blas_threads() == before
    with applied(ProcessSettings(blas_threads=None), safe_mirror_on_signals=False):
        assert _blas_threads() == before


def test_torch_threads_none_leaves_them_alone():
    threads = torch.get_num_threads()
    with applied(ProcessSettings(torch_threads=None), safe_mirror_on_signals=False):
        assert torch.get_num_threads() == threads


@pytest.mark.parametrize(
    "text, says, where, value",
    [
        ("[calibration]\ntorch_threads = 2\n", "[calibration] torch_threads is now [process] torch_threads",
         ("process", "torch_threads"), 2),
        ("[sim.wfs]\npitch_um = 272.0\n", "[sim.wfs] pitch_um is now [wfs] pitch_um", ("wfs", "pitch_um"), 272.0),
        ("[sim.focal]\nadu_per_e = 0.01\n", "[sim.focal] e_per_adu", ("sim", "focal", "e_per_adu"), 100.0),
    ],
)  # fmt: skip
def test_a_moved_key_is_read_from_its_old_place_and_says_where_it_lives_now(tmp_path, caplog, text, says, where, value):
    path = tmp_path / "config.toml"
    path.write_text(text)
    with caplog.at_level(logging.WARNING, "aoctl.config"):
        config = load_config(path)
    for part in where:
        config = getattr(config, part)
    assert config == pytest.approx(value)
    assert says in caplog.text and "move it there" in caplog.text


@pytest.mark.parametrize(
    "text, says",
    [
        ("[calibration]\nlock_file = '/tmp/x'\n", "[calibration] lock_file is no longer used"),
        ("[loop]\ndm_fit_modes = 60\n", "constant of aoctl/control/loop.py"),
        ("[reconstruction]\ninit = 'zero'\n", "the flag --init of aoctl reconstruct"),
        ("[dataset]\ncount = 3\n", "[dataset] is no longer used"),
    ],
)
def test_a_retired_key_is_dropped_with_a_line_that_says_why(tmp_path, caplog, text, says):
    path = tmp_path / "config.toml"
    path.write_text(text)
    with caplog.at_level(logging.WARNING, "aoctl.config"):
        assert load_config(path) is not None
    assert says in caplog.text and "remove it" in caplog.text


def test_an_old_and_a_new_key_that_disagree_are_refused(tmp_path):
    path = tmp_path / "config.toml"
    path.write_text("[calibration]\ntorch_threads = 2\n[process]\ntorch_threads = 3\n")
    with pytest.raises(InputError, match="both set, to different values"):
        load_config(path)
    path.write_text("[sim.wfs]\nadu_per_e = 0\n")
    with pytest.raises(InputError, match="cannot be read as e_per_adu"):
        load_config(path)


def test_the_process_section_is_read(tmp_path):
    path = tmp_path / "config.toml"
    path.write_text("[process]\ntorch_threads = 3\n")
    assert load_config(path).process == ProcessSettings(torch_threads=3)


def test_an_older_lab_config_with_the_machine_wide_lock_file_still_loads_and_says_why_it_is_unused(tmp_path, caplog):
    path = tmp_path / "config.toml"
    path.write_text("[process]\ntorch_threads = 2\ndevice_lock_file = '/run/aoctl/devices.lock'\n")
    with caplog.at_level(logging.WARNING, "aoctl.config"):
        assert load_config(path).process == ProcessSettings(torch_threads=2)
    assert "device_lock_file is no longer used" in caplog.text and "claimed by itself" in caplog.text


def test_every_setting_says_what_it_is():
    from pydantic import BaseModel

    from aoctl.config import Config

    missing = []

    def walk(model: type[BaseModel], prefix: str) -> None:
        for name, field in model.model_fields.items():
            ann = field.annotation
            if isinstance(ann, type) and issubclass(ann, BaseModel):
                walk(ann, f"{prefix}{name}.")
            elif not field.description:
                missing.append(prefix + name)

    walk(Config, "")
    assert missing == []


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="needs two cores to tell one thread from two")
def test_a_thread_that_adopts_the_settings_computes_on_one_core():
    """torch.set_num_threads in the main thread does not reach MKL in a thread started later (OpenMP counts
    are per thread): measured as CPU time twice the wall time on two cores before adopt_in_thread."""
    x = torch.randn(1500, 1500, dtype=torch.float64)
    ratios = {}

    def work(adopt: bool) -> None:
        if adopt:
            adopt_in_thread()
        wall, cpu = time.perf_counter(), time.process_time()
        for _ in range(6):
            x @ x
        ratios[adopt] = (time.process_time() - cpu) / (time.perf_counter() - wall)

    with applied(ProcessSettings(torch_threads=1), safe_mirror_on_signals=False):
        t = threading.Thread(target=work, args=(True,))
        t.start()
        t.join()
    assert ratios[True] < 1.3  # one core busy, not two
