"""How many training steps of a settings file fit a wall-clock budget on this machine.

The trainer draws each batch only once the chunks it is owed are in the buffer
(`chunks_before`), so a step takes the longer of the network's step on the device and the
refresh it waits for from the generator processes.  Both are timed here, briefly: one chunk
rendered on one CPU thread (times the producers, which run in parallel), and a few
forward/backward/Adam steps of the network at the batch size.  The buffer's pre-fill and the
validations come off the budget first.

    python bench/gpu/fit_steps.py SETTINGS.toml SECONDS   # prints the step count on stdout
"""

from __future__ import annotations

import argparse
import sys
import time

import torch

from calibration.training.data import SyntheticChunks
from calibration.training.settings import load_settings
from calibration.unet import UNet


def chunk_seconds(settings) -> float:
    """Seconds one generator process takes for one chunk (the second of two: the first builds the renderer)."""
    torch.set_num_threads(settings.buffer.threads_per_producer)
    maker = SyntheticChunks(settings.data, settings.network.size, settings.buffer.chunk, settings.seed)
    maker(0)
    t0 = time.perf_counter()
    maker(1)
    return time.perf_counter() - t0


def step_seconds(settings, repeats: int = 10) -> float:
    """Seconds of one forward/backward/Adam step of the network at the batch size on the settings' device."""
    device = torch.device(settings.device)
    net = UNet(settings.network).to(device)
    if settings.channels_last:
        net = net.to(memory_format=torch.channels_last)
    optimiser = torch.optim.Adam(net.parameters(), lr=settings.learning_rate)
    size = settings.network.size
    x = torch.randn(settings.batch_size, settings.network.in_channels, size, size, device=device)
    target = torch.randn(settings.batch_size, 1, size, size, device=device)

    def one() -> None:
        optimiser.zero_grad(set_to_none=True)
        loss = ((net(x) - target) ** 2).mean()
        loss.backward()
        optimiser.step()

    for _ in range(3):
        one()
    if device.type == "cuda":
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(repeats):
        one()
    if device.type == "cuda":
        torch.cuda.synchronize()
    return (time.perf_counter() - t0) / repeats


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("settings")
    p.add_argument("seconds", type=float, help="wall-clock budget of the whole training run")
    p.add_argument("--margin", type=float, default=0.85, help="share of the remaining time planned for steps")
    args = p.parse_args()
    s = load_settings(args.settings)
    b = s.buffer
    chunk = chunk_seconds(s)
    fill = b.chunks * chunk / b.producers
    validation = (s.validation_count / b.chunk) * chunk  # the validation set is rendered in the trainer
    net_step = step_seconds(s)
    wait = b.refresh_chunks_per_step * chunk / b.producers
    per_step = max(net_step, wait)
    left = args.seconds - fill - validation
    steps = int(max(left, 0.0) * args.margin / per_step)
    print(
        f"chunk {chunk:.3f} s on one thread, buffer fill {fill:.0f} s, network step {net_step * 1e3:.1f} ms, "
        f"refresh wait {wait * 1e3:.1f} ms per step: {steps} steps in {args.seconds:.0f} s",
        file=sys.stderr,
    )
    if steps < 1:
        print(f"no step fits {args.seconds:.0f} s with these settings", file=sys.stderr)
        return 1
    print(steps)
    return 0


if __name__ == "__main__":
    sys.exit(main())
