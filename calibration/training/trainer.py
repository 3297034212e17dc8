"""The training loop of `aoctl train`: Adam on MSE, checkpoints with exact resume, a log.

A run directory holds settings.toml (what the run is), checkpoint.pt (model, optimiser,
step; weights-only loadable), log.jsonl (training and validation loss) and, at the end,
model.pt + model.json (the network and its card).  Batch s is drawn from seed (seed, s)
out of a buffer whose content depends on s alone (see buffer.py), so a run killed at any
moment and resumed ends with the same weights as one that never stopped.

Under torchrun (WORLD_SIZE > 1) every rank fills its own identical buffer and trains on
its share of each batch with DistributedDataParallel; rank 0 writes the files.
"""

from __future__ import annotations

import json
import math
import os
import platform
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel

from aoctl.core.errors import Cancelled, InputError
from aoctl.core.files import atomic_write
from aoctl.core.progress import StepProgress

from ..augment import augment
from ..network import ModelCard, save_model
from ..unet import TARGET_SCALE_WAVES, UNet, pupil_mask
from .buffer import CircularBuffer, Generators
from .data import SyntheticChunks, TargetMaps
from .progress import Progress
from .settings import TrainingSettings, load_settings, to_toml

LOG_EVERY = 25  # steps between training-loss log lines


class TrainingInterrupted(Cancelled):
    """Ctrl-C (SIGINT) stopped training at a step boundary; the checkpoint of that step is saved."""

    def __init__(self, step: int, saved: bool) -> None:
        super().__init__(f"interrupted at step {step}" + ("; checkpoint saved" if saved else "; nothing new to save"))
        self.step, self.saved = step, saved


class _StopRequest:
    """While active (main thread only), SIGINT asks the loop to stop at the next step boundary instead of
    raising wherever it lands; a second SIGINT raises KeyboardInterrupt at once."""

    def __init__(self) -> None:
        self.asked = False
        self._previous = None

    def _handle(self, signum, frame) -> None:
        if self.asked:
            raise KeyboardInterrupt
        self.asked = True

    def __enter__(self) -> _StopRequest:
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)


def _step_generator(seed: int, step: int) -> torch.Generator:
    state = np.random.SeedSequence([seed, step]).generate_state(2, np.uint32)
    return torch.Generator().manual_seed(int(state[0]) << 32 | int(state[1]))


def learning_rate(settings: TrainingSettings, step: int) -> float:
    """Adam's step size at optimiser step `step` (0-based): constant, or cosine to the final one."""
    if settings.schedule == "constant":
        return settings.learning_rate
    t = min(step / max(settings.steps - 1, 1), 1.0)
    lo, hi = settings.final_learning_rate, settings.learning_rate
    return lo + 0.5 * (hi - lo) * (1.0 + math.cos(math.pi * t))


def chunks_before(step: int, settings: TrainingSettings) -> int:
    """Chunks inserted before batch `step` is drawn: the pre-fill plus the refresh so far."""
    b = settings.buffer
    return b.chunks + int(np.floor(step * b.refresh_chunks_per_step))


def hardware() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        names = [ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name")]
        cpu = names[0] if names else cpu
    except OSError:
        pass
    text = f"{cpu}, {os.cpu_count()} CPU threads, torch {torch.__version__}"
    if torch.cuda.is_available():
        text += ", " + ", ".join(torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count()))
    return text


class _Distributed:
    def __init__(self, device: str) -> None:
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        local = int(os.environ.get("LOCAL_RANK", "0"))
        if device == "cuda":
            if not torch.cuda.is_available():
                raise InputError("--device cuda: no CUDA device is available to torch here")
            self.device = torch.device("cuda", local)
            torch.cuda.set_device(self.device)
        else:
            self.device = torch.device("cpu")
        if self.world > 1 and not dist.is_initialized():
            dist.init_process_group("nccl" if device == "cuda" else "gloo")

    @property
    def main(self) -> bool:
        return self.rank == 0


class Trainer:
    """One run directory's training; `run()` trains (or resumes) to `settings.steps`."""

    def __init__(self, run_dir: str | Path, settings: TrainingSettings | None = None, progress: bool = True) -> None:
        self.run_dir = Path(run_dir)
        saved = self.run_dir / "settings.toml"
        if saved.exists():
            existing = load_settings(saved)
            if settings is not None and settings.model_copy(update={"steps": existing.steps}) != existing:
                raise InputError(
                    f"{self.run_dir} holds a run with other settings; resume it with only --steps changed "
                    "or use a new directory"
                )
            if settings is not None and settings.steps != existing.steps:  # a longer or shorter run: same batches
                atomic_write(saved, lambda f: f.write(to_toml(settings).encode()))
            settings = settings or existing
        elif settings is None:
            raise InputError(f"{self.run_dir}: no run to resume (settings.toml missing) and no settings given")
        self.settings = settings
        self.dist = _Distributed(settings.device)
        if settings.batch_size % self.dist.world:
            raise InputError(f"batch_size {settings.batch_size} is not divisible by {self.dist.world} ranks")
        self.show_progress = progress and self.dist.main
        if settings.threads:
            torch.set_num_threads(settings.threads)
        torch.manual_seed(settings.seed)
        self.net = UNet(settings.network).to(self.dist.device)
        if settings.channels_last:
            self.net = self.net.to(memory_format=torch.channels_last)
        self.optimiser = torch.optim.Adam(self.net.parameters(), lr=settings.learning_rate)
        self.step = 0
        self.samples_seen = 0
        self.wall_seconds = 0.0
        if not self.checkpoint_path.exists() and settings.init_weights:
            self._load_initial_weights(Path(settings.init_weights))
        self._load_checkpoint()
        if self.dist.main:  # only now: a command that failed above leaves no run directory behind
            self.run_dir.mkdir(parents=True, exist_ok=True)
            if not saved.exists():
                atomic_write(saved, lambda f: f.write(to_toml(settings).encode()))
        self.model = DistributedDataParallel(self.net, broadcast_buffers=False) if self.dist.world > 1 else self.net
        size = settings.network.size
        self.targets = TargetMaps(settings.data.modes, size)
        self.mask = pupil_mask(size).to(self.dist.device)
        self._mask_fraction = float(self.mask.mean())

    # --- files -------------------------------------------------------------------------
    @property
    def checkpoint_path(self) -> Path:
        return self.run_dir / "checkpoint.pt"

    @property
    def log_path(self) -> Path:
        return self.run_dir / "log.jsonl"

    def _load_initial_weights(self, path: Path) -> None:
        try:
            state = torch.load(path, map_location=self.dist.device, weights_only=True)
            self.net.load_state_dict(state.get("model", state) if isinstance(state, dict) else state)
        except Exception as e:  # noqa: BLE001 - a bad file is reported in one line
            raise InputError(f"{path}: cannot start from these weights ({type(e).__name__}: {e})") from None

    def _load_checkpoint(self) -> None:
        if not self.checkpoint_path.exists():
            return
        try:
            ck = torch.load(self.checkpoint_path, map_location=self.dist.device, weights_only=True)
            self.net.load_state_dict(ck["model"])
            self.optimiser.load_state_dict(ck["optimiser"])
        except Exception as e:  # noqa: BLE001 - a damaged checkpoint is a bad file, reported in one line
            raise InputError(f"{self.checkpoint_path}: unreadable checkpoint ({type(e).__name__}: {e})") from None
        self.step = int(ck["step"])
        self.samples_seen = int(ck["samples_seen"])
        self.wall_seconds = float(ck["wall_seconds"])
        if self.dist.main:
            self._truncate_log(self.step)

    def _truncate_log(self, step: int) -> None:
        """Drop log lines written after the checkpoint we resume from (they will be written again)."""
        if not self.log_path.exists():
            return
        kept = [
            line
            for line in self.log_path.read_text().splitlines()
            if line.strip() and json.loads(line).get("step", 0) <= step
        ]
        atomic_write(self.log_path, lambda f: f.write("".join(k + "\n" for k in kept).encode()))

    def save_checkpoint(self) -> None:
        if not self.dist.main:
            return
        ck = {
            "model": self.net.state_dict(),
            "optimiser": self.optimiser.state_dict(),
            "step": self.step,
            "samples_seen": self.samples_seen,
            "wall_seconds": self.wall_seconds,
        }
        atomic_write(self.checkpoint_path, lambda f: torch.save(ck, f))

    def _log(self, **entry) -> None:
        if self.dist.main:
            with self.log_path.open("a") as f:
                f.write(json.dumps(entry) + "\n")

    # --- data --------------------------------------------------------------------------
    def _validation_set(self) -> tuple[torch.Tensor, torch.Tensor]:
        s = self.settings
        maker = SyntheticChunks(s.data, s.network.size, s.validation_count, s.validation_seed)
        images, coefficients = maker(0)
        return torch.as_tensor(images).float(), torch.as_tensor(coefficients)

    def _batch(self, buffer: CircularBuffer, step: int) -> tuple[torch.Tensor, torch.Tensor]:
        s = self.settings
        g = _step_generator(s.seed, step)
        idx = torch.randint(buffer.capacity, (s.batch_size,), generator=g)
        strength = float(torch.rand((), generator=g))
        idx = idx[self.dist.rank :: self.dist.world]
        images, coefficients = buffer.sample(idx)
        if s.augment:
            images = augment(images, strength, g)
        return images, coefficients

    def _prepare(self, images: torch.Tensor) -> torch.Tensor:
        x = images.to(self.dist.device, non_blocking=True)
        return x.contiguous(memory_format=torch.channels_last) if self.settings.channels_last else x

    @torch.no_grad()
    def validate(self, images: torch.Tensor, coefficients: torch.Tensor, batch: int = 64) -> dict[str, float]:
        """Validation MSE (normalised units) and the map RMS error over the pupil in waves."""
        self.net.eval()
        total = 0.0
        for lo in range(0, len(images), batch):
            pred = self.net(self._prepare(images[lo : lo + batch]))
            target = self.targets(coefficients[lo : lo + batch].to(self.dist.device))
            total += float(((pred - target) ** 2).sum())
        self.net.train()
        n_pixels = images.shape[0] * images.shape[-1] * images.shape[-2]
        mse = total / n_pixels
        return {"val_loss": mse, "val_rms_waves": float(np.sqrt(mse / self._mask_fraction)) * TARGET_SCALE_WAVES}

    def validation_figures(self) -> dict[str, float]:
        return self.validate(*self._validation_set())

    # --- the loop ----------------------------------------------------------------------
    def run(self, stop_after: int | None = None) -> dict[str, float]:
        """Train to settings.steps (or `stop_after` more steps); returns the last validation figures."""
        s = self.settings
        end = s.steps if stop_after is None else min(s.steps, self.step + stop_after)
        val_images, val_coefficients = self._validation_set()
        figures: dict[str, float] = {}
        if self.step >= end:
            return self.validate(val_images, val_coefficients)
        image_shape = (2, s.network.size, s.network.size)
        buffer = CircularBuffer(s.buffer.capacity, s.buffer.chunk, image_shape, s.data.modes)
        maker = SyntheticChunks(s.data, s.network.size, s.buffer.chunk, s.seed)
        fill = StepProgress() if self.show_progress and self.dist.main else None
        t_last = time.perf_counter()  # wall_seconds counts the buffer fill too: it is part of the cost
        with (
            _StopRequest() as stop,
            Generators(buffer, maker, s.buffer.producers, s.buffer.threads_per_producer) as generators,
        ):
            first = chunks_before(self.step, s) - s.buffer.chunks

            def check() -> None:
                generators.check()
                if stop.asked:
                    raise TrainingInterrupted(self.step, saved=False)

            def filled(_step: str, have: int, need: int) -> None:
                if fill is not None:
                    fill(
                        f"filling the training buffer ({s.buffer.capacity} samples, in chunks)",
                        have - first,
                        need - first,
                    )

            generators.start(first)
            buffer.allow(chunks_before(self.step, s))
            buffer.wait_for(chunks_before(self.step, s), check, step_progress=filled)
            progress = Progress(end, self.step, enabled=self.show_progress)  # from here: the training's own rate
            self.net.train()
            losses: list[float] = []
            while self.step < end:
                if stop.asked:
                    self.save_checkpoint()
                    progress.close()
                    raise TrainingInterrupted(self.step, saved=True)
                need = chunks_before(self.step, s)
                buffer.allow(need)
                buffer.wait_for(need, check)
                images, coefficients = self._batch(buffer, self.step)
                buffer.allow(chunks_before(self.step + 1, s))  # generators work during the step
                pred = self.model(self._prepare(images))
                loss = torch.nn.functional.mse_loss(pred, self.targets(coefficients.to(self.dist.device)))
                self.optimiser.zero_grad(set_to_none=True)
                loss.backward()
                for group in self.optimiser.param_groups:
                    group["lr"] = learning_rate(s, self.step)
                self.optimiser.step()
                self.step += 1
                self.samples_seen += s.batch_size
                last_loss = loss.item()
                losses.append(last_loss)
                now = time.perf_counter()
                self.wall_seconds += now - t_last
                t_last = now
                if self.step % LOG_EVERY == 0 or self.step == end:
                    self._log(step=self.step, samples=self.samples_seen, train_loss=float(np.mean(losses)))
                    losses = []
                if self.step % s.validate_every == 0 or self.step == s.steps:
                    figures = self.validate(val_images, val_coefficients)
                    self._log(step=self.step, samples=self.samples_seen, wall_s=round(self.wall_seconds, 1), **figures)
                    progress.values(**figures)
                if self.step % s.checkpoint_every == 0 or self.step == end:
                    self.save_checkpoint()
                progress.update(self.step, loss=last_loss, samples_per_s=s.batch_size * progress.rate())
        progress.close()
        if self.step >= s.steps and self.dist.main:
            self.export(figures or self.validate(val_images, val_coefficients))
        if self.dist.world > 1:
            dist.barrier()
        return figures

    def export(self, validation: dict[str, float]) -> Path:
        """Write model.pt + model.json (the card) into the run directory."""
        s = self.settings
        card = ModelCard(
            network=s.network,
            modes=s.data.modes,
            pixel_scale=s.data.pixel_scale,
            diversity=tuple(s.data.diversity),
            training_pupil_pixels=s.data.pupil_pixels,
            samples_seen=s.prior_samples + self.samples_seen,
            steps=self.step,
            wall_seconds=round(s.prior_seconds + self.wall_seconds, 1),
            hardware=hardware() + (f", {self.dist.world} ranks" if self.dist.world > 1 else ""),
            seed=s.seed,
            validation={k: float(v) for k, v in validation.items()},
            notes=f"trained by `aoctl train`; python {sys.version.split()[0]}"
            + (f"; fine-tuned from {s.init_weights}" if s.init_weights else ""),
        )
        return save_model(self.net, card, self.run_dir / "model")
