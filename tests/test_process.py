"""[process]: process-wide settings applied by the entry points and put back after."""

import signal
import sys

import pytest
import torch

from aoctl.config import load_config
from aoctl.errors import InputError
from aoctl.process import ProcessSettings, applied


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


def test_torch_threads_none_leaves_them_alone():
    threads = torch.get_num_threads()
    with applied(ProcessSettings(torch_threads=None), safe_mirror_on_signals=False):
        assert torch.get_num_threads() == threads


@pytest.mark.parametrize(
    "text, says",
    [
        ("[calibration]\nlock_file = '/tmp/x'\n", "[calibration] lock_file is now [process] device_lock_file"),
        ("[calibration]\ntorch_threads = 2\n", "[process] torch_threads"),
        ("[loop]\ndm_fit_modes = 60\n", "constant of aoctl/control/loop.py"),
        ("[sim.wfs]\npitch_um = 272.0\n", "[sim.wfs] pitch_um is now [wfs]"),
        ("[sim.focal]\nadu_per_e = 0.01\n", "[sim.focal] e_per_adu"),
    ],
)
def test_a_moved_key_says_where_it_went(tmp_path, text, says):
    path = tmp_path / "config.toml"
    path.write_text(text)
    with pytest.raises(InputError, match=None) as e:
        load_config(path)
    assert says in str(e.value) and "\n" not in str(e.value)


def test_the_process_section_is_read(tmp_path):
    path = tmp_path / "config.toml"
    path.write_text("[process]\ntorch_threads = 3\ndevice_lock_file = '/tmp/lock'\n")
    assert load_config(path).process == ProcessSettings(torch_threads=3, device_lock_file="/tmp/lock")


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
