"""The hybrid method of Rodimkov et al. sec. 3.5: network first guess -> Zernike projection -> L-BFGS on all planes.

The network takes its two planes (-0.5 and 0 waves of Z_4) from whatever planes are
given, as normalised amplitudes (what it was trained on); L-BFGS then matches every given
plane, on the recorded frames themselves where there are any (`RecordedFrames.preview`
holds the network's view of them).  Where the refined start still matches the data
poorly (`quality.matches`), a few more starts scattered around the network's guess, plus
zero, run as one batch and the best objective wins: a start outside the basin costs a
retry, not a wrong answer.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .lbfgs import FIRST_FREE, LbfgsReconstructor, Reconstruction, RecordedFrames
from .network import TrainedNetwork
from .protocol import radial_orders
from .quality import matches


@dataclass(frozen=True)
class HybridOptions:
    """Fallback of the hybrid method (see module docstring)."""

    accept_ncc: float = 0.995
    fallback_starts: int = 6
    fallback_spread_waves: float = 0.2  # RMS per mode of the scatter, times 1/n_j as the protocol
    seed: int = 0


def network_view(data: np.ndarray | RecordedFrames) -> np.ndarray:
    """Normalised amplitudes (S, K, H, W) for the network."""
    if isinstance(data, RecordedFrames):
        if data.preview is None:
            raise ValueError("recorded frames need their normalised-amplitude preview for the network")
        return data.preview
    return np.asarray(data)


class NetworkReconstructor:
    """Net alone: the network's map projected on Noll modes."""

    def __init__(self, network: TrainedNetwork, n_modes: int, pixel_scale: float) -> None:
        self.network, self.n_modes, self.pixel_scale = network, n_modes, pixel_scale

    def reconstruct_batch(self, data: np.ndarray | RecordedFrames, diversity) -> list[Reconstruction]:
        t0 = time.perf_counter()
        c = self.network.coefficients(network_view(data), diversity, self.n_modes, self.pixel_scale)
        seconds = (time.perf_counter() - t0) / max(len(c), 1)
        return [Reconstruction(coefficients=ci, objective=float("nan"), seconds=seconds, evaluations=0) for ci in c]


class HybridReconstructor:
    """Network start, L-BFGS refinement on all planes, fallback starts where the match is poor."""

    def __init__(
        self,
        network: TrainedNetwork,
        lbfgs: LbfgsReconstructor,
        pixel_scale: float,
        options: HybridOptions | None = None,
    ) -> None:
        self.network, self.lbfgs, self.pixel_scale = network, lbfgs, pixel_scale
        self.options = options or HybridOptions()
        self.n_modes = lbfgs.n_modes

    def fallback_starts(self, guess: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """(fallback_starts, n_modes): zero, then the guess plus scatter of RMS spread / n_j per mode."""
        o = self.options
        scale = o.fallback_spread_waves / np.maximum(radial_orders(self.n_modes), 1)
        starts = guess[None] + rng.standard_normal((o.fallback_starts, self.n_modes)) * scale
        starts[0] = 0.0
        starts[:, :FIRST_FREE] = 0.0
        return starts

    def reconstruct_batch(
        self, data: np.ndarray | RecordedFrames, diversity, seed_offset: int = 0
    ) -> list[Reconstruction]:
        t0 = time.perf_counter()
        a = data if isinstance(data, RecordedFrames) else np.asarray(data)
        view = network_view(a)
        n_planes = view.shape[1]
        guess = self.network.coefficients(view, diversity, self.n_modes, self.pixel_scale)
        results = self.lbfgs.reconstruct_starts(a, diversity, guess[:, None])
        o = self.options
        poor = [i for i, r in enumerate(results) if not matches(r, n_planes, o.accept_ncc)]
        if poor and o.fallback_starts > 0:
            starts = np.stack(
                [self.fallback_starts(guess[i], np.random.default_rng([o.seed, seed_offset + i])) for i in poor]
            )
            retried = self.lbfgs.reconstruct_starts(a[poor], diversity, starts)
            for i, r in zip(poor, retried, strict=True):
                first = results[i]
                if r.objective < first.objective:
                    r.start = 1 + r.start
                    r.all_objectives = [first.objective, *r.all_objectives]
                    r.evaluations += first.evaluations
                    results[i] = r
                else:
                    first.evaluations += r.evaluations
                    first.all_objectives += r.all_objectives
        seconds = (time.perf_counter() - t0) / len(a)
        for r in results:
            r.seconds = seconds
        return results
