"""Training: the circular buffer under concurrency, dead generators, exact resume after kill -9."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from aoctl.cli.main import main
from calibration.training.buffer import CircularBuffer, GeneratorDiedError, Generators
from calibration.training.settings import load_settings
from tests.hv_rig import wait_until

CHUNK, SIDE = 8, 16


class StampedChunks:
    """Every pixel and coefficient of sample i of chunk k holds k * CHUNK + i; slow enough to interleave."""

    def __init__(self, fail_at: int | None = None, delay_s: float = 0.0) -> None:
        self.fail_at, self.delay_s = fail_at, delay_s

    def __call__(self, k):
        if k == self.fail_at:
            raise RuntimeError(f"generator fault injected at chunk {k}")
        time.sleep(self.delay_s)
        stamp = (k * CHUNK + np.arange(CHUNK, dtype=np.float32)) % 2048  # exact in float16
        images = np.broadcast_to(stamp[:, None, None, None], (CHUNK, 2, SIDE, SIDE)).copy()
        return images, np.repeat(stamp[:, None], 3, axis=1)


@pytest.fixture(autouse=True)
def _deadline():
    """A deadlock fails the test instead of hanging the suite."""
    signal.signal(signal.SIGALRM, lambda *_: pytest.fail("timed out: deadlock?"))
    signal.alarm(120)
    yield
    signal.alarm(0)


@pytest.mark.slow
def test_concurrent_producers_never_tear_a_sample():
    buf = CircularBuffer(capacity=4 * CHUNK, chunk=CHUNK, image_shape=(2, SIDE, SIDE), n_coefficients=3)
    total = 60
    with Generators(buf, StampedChunks(), n=3) as gens:
        gens.start(0)
        buf.allow(total)
        g = torch.Generator().manual_seed(0)
        draws = 0
        while buf.inserted < total:
            images, coefficients = buf.sample(torch.randint(buf.capacity, (16,), generator=g))
            flat = images.flatten(1)
            # each sample is whole: one stamp everywhere, matching its coefficients
            assert torch.all(flat == flat[:, :1]) and torch.all(coefficients == flat[:, :1])
            draws += 1
            gens.check()
        buf.wait_for(total, gens.check)
    # in-order insertion: slot s holds the last chunk with id = s mod 4
    assert buf.slot_chunk.tolist() == [56, 57, 58, 59]
    stamps = buf.images[:, 0, 0, 0].float().numpy()
    expected = np.concatenate([(k * CHUNK + np.arange(CHUNK)) % 2048 for k in (56, 57, 58, 59)])
    assert np.array_equal(stamps, expected) and draws > 0


@pytest.mark.slow  # seconds: the README's command stays under 3 min
def test_generators_never_run_ahead_of_what_the_trainer_allowed():
    buf = CircularBuffer(capacity=2 * CHUNK, chunk=CHUNK, image_shape=(2, SIDE, SIDE), n_coefficients=3)
    with Generators(buf, StampedChunks(), n=2) as gens:
        gens.start(5)
        buf.allow(7)
        buf.wait_for(7, gens.check)
        assert wait_until(lambda: buf.held_back == 7, 30.0)  # a generator has chunk 7 ready and waits
        assert buf.inserted == 7  # chunks 5 and 6 only; 7 waits for permission
        buf.allow(9)
        buf.wait_for(9, gens.check)
    assert sorted(buf.slot_chunk.tolist()) == [7, 8]


@pytest.mark.slow  # seconds of work: the README's command stays under 3 min
def test_a_dead_generator_is_reported():
    buf = CircularBuffer(capacity=2 * CHUNK, chunk=CHUNK, image_shape=(2, SIDE, SIDE), n_coefficients=3)
    with Generators(buf, StampedChunks(fail_at=3), n=2) as gens:
        gens.start(0)
        buf.allow(10)
        with pytest.raises(GeneratorDiedError, match=r"generator process 1 .* died with exit code 1"):
            buf.wait_for(10, gens.check)
        assert buf.inserted == 3


TINY = [
    "--modes", "6", "--width", "2", "--size", "32", "--pupil-pixels", "32", "--capacity", "32", "--chunk", "8",
    "--producers", "2", "--refresh", "0.5", "--batch-size", "4", "--validation-count", "8",
    "--validate-every", "4", "--checkpoint-every", "3", "--threads", "1", "--quiet",
]  # fmt: skip


def _train(run_dir: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "aoctl", "train", str(run_dir), *TINY, *extra],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _weights(run_dir: Path) -> dict:
    return torch.load(run_dir / "model.pt", weights_only=True)


@pytest.mark.slow
def test_killed_run_resumes_to_the_same_weights(tmp_path):
    straight, killed = tmp_path / "straight", tmp_path / "killed"
    ref = _train(straight, "--steps", "14")
    victim = _train(killed, "--steps", "14", "--checkpoint-every", "1")
    deadline = time.monotonic() + 90
    log = killed / "log.jsonl"
    while time.monotonic() < deadline:  # kill -9 somewhere after step 5, mid-run
        if log.exists() and any('"step": 8' in ln for ln in log.read_text().splitlines()):
            break
        time.sleep(0.02)
    os.kill(victim.pid, signal.SIGKILL)
    victim.wait()
    assert ref.wait(120) == 0, ref.stderr.read()
    assert not (killed / "model.pt").exists()
    resumed = subprocess.run(
        [sys.executable, "-m", "aoctl", "train", str(killed)], capture_output=True, text=True, timeout=120
    )
    assert resumed.returncode == 0, resumed.stderr
    assert "resuming" in resumed.stderr
    a, b = _weights(straight), _weights(killed)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    steps = [int(ln.split('"step": ')[1].split(",")[0]) for ln in (killed / "log.jsonl").read_text().splitlines()]
    assert steps == sorted(steps) and steps[-1] == 14  # no entry repeated after the resume
    card = load_settings(killed / "settings.toml")
    assert card.steps == 14 and card.checkpoint_every == 1


def test_train_refuses_bad_settings(tmp_path, capsys):
    bad = tmp_path / "s.toml"
    bad.write_text("steps = 0\n")
    assert main(["train", str(tmp_path / "r"), "--settings", str(bad)]) == 2
    assert "steps" in capsys.readouterr().err
    bad.write_text("[buffer]\ncapacity = 30\nchunk = 8\n")
    assert main(["train", str(tmp_path / "r"), "--settings", str(bad)]) == 2
    assert "multiple of chunk" in capsys.readouterr().err
    assert main(["train", str(tmp_path / "nothing"), "--export"]) == 2
    assert "no checkpoint" in capsys.readouterr().err
    assert not (tmp_path / "nothing").exists()  # the folder it failed on is not made
    assert main(["train", str(tmp_path / "r2"), "--validation-count", "4", "--seed", "1000003"]) == 2
    assert "validation_seed must differ" in capsys.readouterr().err


def test_a_failed_train_command_leaves_no_run_directory(tmp_path, capsys):
    run = tmp_path / "new"
    assert main(["train", str(run), *TINY, "--init-weights", str(tmp_path / "missing.pt")]) == 2
    assert "cannot start from these weights" in capsys.readouterr().err
    assert main(["train", str(tmp_path / "other"), "--export"]) == 2
    assert not run.exists() and not (tmp_path / "other").exists()


@pytest.mark.slow
def test_changed_settings_on_resume_are_refused(tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["train", str(run), *TINY, "--steps", "2"]) == 0
    assert (run / "model.pt").exists() and (run / "model.json").exists()
    assert main(["train", str(run), "--width", "3"]) == 2
    assert "other settings" in capsys.readouterr().err
    assert main(["train", str(run), "--steps", "3"]) == 0  # only the length may change


@pytest.mark.slow
@pytest.mark.skipif(sys.platform != "linux", reason="torchrun with gloo on loopback")
def test_torchrun_two_ranks_on_cpu(tmp_path):
    """DistributedDataParallel under torchrun: two CPU ranks (gloo) train one model."""
    run = tmp_path / "ddp"
    proc = subprocess.run(
        [
            sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
            "-m", "aoctl", "train", str(run), *TINY, "--steps", "3",
        ],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    card = (run / "model.json").read_text()
    assert '"steps": 3' in card and "2 ranks" in card


@pytest.mark.slow
def test_ctrl_c_saves_the_step_it_stopped_at_and_resumes_to_the_same_weights(tmp_path):
    straight, stopped = tmp_path / "straight", tmp_path / "stopped"
    ref = _train(straight, "--steps", "14")
    victim = subprocess.Popen(  # no --quiet: the buffer fill's progress is shown (plain lines: not a terminal)
        [sys.executable, "-m", "aoctl", "train", str(stopped), *[a for a in TINY if a != "--quiet"], "--steps", "14",
         "--checkpoint-every", "100"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    log = stopped / "log.jsonl"
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline and not (log.exists() and '"step": 4' in log.read_text()):
        time.sleep(0.02)
    victim.send_signal(signal.SIGINT)  # as Ctrl-C does (the producers ignore it: the trainer stops them)
    _, err = victim.communicate(timeout=60)
    assert victim.returncode == 130, err
    assert "Traceback" not in err and "checkpoint saved" in err
    assert "filling the training buffer" in err
    step = int(err.split("interrupted at step ")[1].split(";")[0])
    assert step >= 4 and torch.load(stopped / "checkpoint.pt", weights_only=True)["step"] == step
    assert ref.wait(120) == 0, ref.stderr.read()
    resumed = subprocess.run(
        [sys.executable, "-m", "aoctl", "train", str(stopped)], capture_output=True, text=True, timeout=120
    )
    assert resumed.returncode == 0, resumed.stderr
    a, b = _weights(straight), _weights(stopped)
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_the_cosine_schedule_runs_from_the_first_step_size_to_the_last():
    from calibration.training.settings import validate_settings
    from calibration.training.trainer import learning_rate

    s = validate_settings({"steps": 101, "learning_rate": 1e-3, "schedule": "cosine", "final_learning_rate": 1e-5})
    rates = [learning_rate(s, k) for k in range(101)]
    assert rates[0] == pytest.approx(1e-3) and rates[-1] == pytest.approx(1e-5)
    assert rates[50] == pytest.approx(0.5 * (1e-3 + 1e-5))
    assert all(a >= b for a, b in zip(rates, rates[1:], strict=False))
    assert learning_rate(validate_settings({"learning_rate": 2e-4}), 500) == 2e-4  # constant by default
    with pytest.raises(Exception, match="final_learning_rate"):
        validate_settings({"schedule": "cosine", "learning_rate": 1e-4, "final_learning_rate": 1e-3})
