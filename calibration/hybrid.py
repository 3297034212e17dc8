"""The hybrid method of Rodimkov et al. sec. 3.5: network first guess -> Zernike projection -> L-BFGS on all planes.

The network takes its two planes (-0.5 and 0 waves of Z_4) from whatever planes are
given, as normalised amplitudes (what it was trained on); L-BFGS then matches every given
plane, on the recorded frames themselves where there are any (`RecordedFrames.preview`
holds the network's view of them).  Where the refined start still matches the data
poorly (`quality.matches`), the reconstruction escalates, each stage only for the samples
still matched poorly and the best objective so far kept:
1. "repoint" (frames): L-BFGS from the guess again, each plane's pointing started where the
   first answer put it, not at the plane's centroid;
2. "misell": a multi-plane Gerchberg-Saxton retrieval seeded with the network's guess
   (`misell`), refined by L-BFGS;
3. "fallback": a few starts scattered around the network's guess, plus zero, as one batch.
A start outside the basin costs a retry, not a wrong answer; so frame fits escalate at a
stricter line (`escalate_excess`) than the one that warns.  Every L-BFGS start, the first
included, runs on a coarser model pupil (`search_pupil_pixels`), which decides the basin at
a fraction of the cost, and only each sample's best is refined on the full one; an answer whose
phase is too steep for the full one's sampling is refined last on a finer one (`sampling`).  Without a network
(`--method misell`) the first start is zero and the same stages follow.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from .lbfgs import FIRST_FREE, LbfgsReconstructor, Reconstruction, RecordedFrames
from .misell import MisellOptions, MisellStart
from .network import TrainedNetwork
from .protocol import radial_orders
from .quality import CHI2_SEARCH, EXCESS_SEARCH, NCC_ACCEPT, matches
from .sampling import SLOPE_LINE_WAVES, needed_sampling, phase_slope


@dataclass(frozen=True)
class HybridOptions:
    """The escalation stages of the hybrid method (see module docstring)."""

    accept_ncc: float = NCC_ACCEPT
    # frames: escalate where a plane leaves more than this share of its signal unexplained
    # (quality.excess, quality.EXCESS_SEARCH: docs/decisions.md); a retry costs only time
    escalate_excess: float = EXCESS_SEARCH
    escalate_chi2: float = CHI2_SEARCH  # ... unless its chi2 per pixel is under this
    misell_iterations: int = 100  # 0: no Misell stage
    misell_starts: int = 4  # seeds of the retrieval: the guess, then the guess plus scatter
    misell_spread_waves: float = 0.5  # RMS per mode of that scatter, times 1/n_j
    fallback_starts: int = 6
    fallback_spread_waves: float = 0.2  # RMS per mode of the scatter, times 1/n_j as the protocol
    # frames: first a stage from the guess again, each plane's pointing started where the answer so far put it
    repoint: bool = True
    misell_first: bool = True  # the Misell stage before the scattered starts (False: after them)
    screen_iterations: int = 0  # > 0: several starts run this many iterations, only the best goes on
    search_pupil_pixels: int | None = 128  # model sampling every L-BFGS start runs on (None: the full one)
    # an answer whose phase changes faster than this per model sample (99th percentile) is refined
    # on a model fine enough for it (`sampling.needed_sampling`); None: never
    resolve_slope_waves: float | None = SLOPE_LINE_WAVES
    seed: int = 0

    def stages(self, network: bool, frames: bool = True) -> list[str]:
        """The stages a sample may pass, in order (named in the JSON report).  Repoint fits frames only:
        on amplitudes the NCC places each plane by whole-pixel shifts of its own."""
        out = ["network"] if network else []
        out.append("lbfgs")
        if self.repoint and frames:
            out.append("repoint")
        later = []
        if self.misell_iterations > 0:
            later.append("misell")
        if self.fallback_starts > 0:
            later.append("fallback")
        return out + (later if self.misell_first else later[::-1])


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
    """First guess (network, or zero without one), L-BFGS, then the escalation stages where the match is poor."""

    def __init__(
        self,
        network: TrainedNetwork | None,
        lbfgs: LbfgsReconstructor,
        pixel_scale: float,
        options: HybridOptions | None = None,
    ) -> None:
        self.network, self.lbfgs, self.pixel_scale = network, lbfgs, pixel_scale
        self.options = options or HybridOptions()
        self.n_modes = lbfgs.n_modes
        coarse = self.options.search_pupil_pixels
        self.search = lbfgs.resampled(coarse) if coarse and coarse < lbfgs.pupil_pixels else lbfgs
        self._finer: dict[int, LbfgsReconstructor] = {}
        self.misell = None
        if self.options.misell_iterations > 0:
            model = lbfgs.model
            self.misell = MisellStart(
                self.n_modes,
                model.shape,
                pixel_scale,
                MisellOptions(iterations=self.options.misell_iterations),
                model.device,
            )

    def _scattered(self, guess: np.ndarray, count: int, spread_waves: float, rng: np.random.Generator) -> np.ndarray:
        """(count, n_modes): the guess plus scatter of RMS spread / n_j per mode; piston and tilt 0."""
        scale = spread_waves / np.maximum(radial_orders(self.n_modes), 1)
        starts = guess[None] + rng.standard_normal((count, self.n_modes)) * scale
        starts[:, :FIRST_FREE] = 0.0
        return starts

    def fallback_starts(self, guess: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """(fallback_starts, n_modes): zero, then the guess plus scatter of RMS spread / n_j per mode."""
        o = self.options
        starts = self._scattered(guess, o.fallback_starts, o.fallback_spread_waves, rng)
        starts[0] = 0.0
        return starts

    @staticmethod
    def _finished(data, diversity, leads: list[Reconstruction], lbfgs: LbfgsReconstructor) -> list[Reconstruction]:
        """Each sample's leading start run on by `lbfgs` to its end, from its pointing too; efforts add up."""
        pointing = None if leads[0].pointing is None else np.stack([r.pointing for r in leads])
        finished = lbfgs.reconstruct_starts(
            data, diversity, np.stack([r.coefficients for r in leads])[:, None], pointing=pointing
        )
        for s, f in zip(leads, finished, strict=True):
            f.evaluations += s.evaluations
            f.start = s.start
            f.all_objectives = [o if k != s.start else f.objective for k, o in enumerate(s.all_objectives)]
        return finished

    def _screened(
        self, data, diversity, starts: np.ndarray, pointing: np.ndarray | None = None
    ) -> list[Reconstruction]:
        """The best of several starts (S, P, M) per sample, ended on the full model sampling.

        `pointing` (frames): each plane's starting tip and tilt, as `reconstruct_starts` takes it.

        The starts run on the search model (`search_pupil_pixels`), where a sample's
        basin is decided at a fraction of the cost, and the best of them is then refined
        on the full one, whose objective is what the stages compare.  With
        `screen_iterations`, every start runs only that many iterations and the best goes
        on: a start that is no better than the others by then rarely ends better.
        """
        n = self.options.screen_iterations
        search = self.search
        if starts.shape[1] > 1 and n > 0:
            short = replace(search.settings, max_iter=n, max_eval=None)
            tried = search.reconstruct_starts(data, diversity, starts, short, pointing=pointing)
            leads = self._finished(data, diversity, tried, search)
        else:
            leads = search.reconstruct_starts(data, diversity, starts, pointing=pointing)
        return leads if search is self.lbfgs else self._finished(data, diversity, leads, self.lbfgs)

    def _misell_stage(self, a, view, diversity, guess, poor: list[int], seed_offset: int) -> list[Reconstruction]:
        """L-BFGS from Misell's retrieval seeded with the guess and with scattered copies of it."""
        o = self.options
        p = o.misell_starts
        seeds = np.repeat(guess[poor][:, None], p, axis=1)
        for n, i in enumerate(poor):
            if p > 1:
                rng = np.random.default_rng([o.seed, seed_offset + i, 1])
                seeds[n, 1:] = self._scattered(guess[i], p - 1, o.misell_spread_waves, rng)
        retrieved = self.misell(np.repeat(view[poor], p, axis=0), diversity, start=seeds.reshape(-1, self.n_modes))
        return self._screened(a[poor], diversity, retrieved.reshape(len(poor), p, -1))

    def _repoint_stage(self, a, diversity, guess, poor: list[int], results) -> list[Reconstruction]:
        """L-BFGS from the guess again, each plane's pointing started where the answer so far put it.

        A strong aberration moves the spot's centroid, where the pointing starts, by its coma and
        by the light the frame cuts off (2-5 pixels at 0.8-1 wave RMS); on the way from there the
        pointing finds its place but drags the coefficients into another minimum.  Started again
        from the guess with that pointing, they are not dragged (docs/decisions.md).
        """
        pointing = np.stack([results[i].pointing for i in poor])
        return self._screened(a[poor], diversity, guess[poor][:, None], pointing)

    def _fallback_stage(self, a, view, diversity, guess, poor: list[int], seed_offset: int) -> list[Reconstruction]:
        """L-BFGS from zero and from starts scattered around the guess."""
        o = self.options
        rngs = [np.random.default_rng([o.seed, seed_offset + i]) for i in poor]
        starts = np.stack([self.fallback_starts(guess[i], rng) for i, rng in zip(poor, rngs, strict=True)])
        return self._screened(a[poor], diversity, starts)

    def resolve(self, data, diversity, results: list[Reconstruction]) -> list[Reconstruction]:
        """Each answer too steep for the full model's sampling refined on a finer one (`sampling`)."""
        line = self.options.resolve_slope_waves
        if line is None:
            return results
        model = self.lbfgs.model
        wavefronts = model.wavefront(np.stack([r.coefficients for r in results])).double().cpu().numpy()
        n_pixels = self.lbfgs.pupil_pixels
        need = [needed_sampling(slope, n_pixels, line) for slope in phase_slope(wavefronts, model.pupil)]
        for n in sorted(set(need) - {n_pixels}):
            which = [i for i, k in enumerate(need) if k == n]
            if n not in self._finer:
                self._finer[n] = self.lbfgs.resampled(n)
            refined = self._finished(data[which], diversity, [results[i] for i in which], self._finer[n])
            for i, r in zip(which, refined, strict=True):
                r.stage, r.pupil_pixels = results[i].stage, n
                results[i] = r
        return results

    def _poor(self, results: list[Reconstruction], n_planes: int) -> list[int]:
        o = self.options
        lines = (o.accept_ncc, o.escalate_excess, o.escalate_chi2)
        return [i for i, r in enumerate(results) if not matches(r, n_planes, *lines)]

    @staticmethod
    def _keep_best(results: list[Reconstruction], which: list[int], retried: list[Reconstruction], stage: str) -> None:
        """Sample which[n] keeps the lower objective of results[which[n]] and retried[n] (from `stage`);
        efforts add up."""
        for i, r in zip(which, retried, strict=True):
            first = results[i]
            if r.objective < first.objective:
                r.stage = stage
                r.start = len(first.all_objectives) + r.start
                r.all_objectives = [*first.all_objectives, *r.all_objectives]
                r.evaluations += first.evaluations
                results[i] = r
            else:
                first.evaluations += r.evaluations
                first.all_objectives += r.all_objectives

    def reconstruct_batch(
        self, data: np.ndarray | RecordedFrames, diversity, seed_offset: int = 0, guess: np.ndarray | None = None
    ) -> list[Reconstruction]:
        """Each sample's answer; `guess` (S, n_modes) waves, where given, is the first guess in place of
        the network's (bench/table1.py's oracle rows: what the search makes of a better one)."""
        t0 = time.perf_counter()
        a = data if isinstance(data, RecordedFrames) else np.asarray(data)
        view = network_view(a)
        n_planes = view.shape[1]
        if guess is not None:
            guess = np.asarray(guess, float)
            if guess.shape != (len(view), self.n_modes):
                raise ValueError(f"a guess must be ({len(view)}, {self.n_modes}), got {guess.shape}")
        elif self.network is not None:
            guess = self.network.coefficients(view, diversity, self.n_modes, self.pixel_scale)
        else:
            guess = np.zeros((len(view), self.n_modes))
        results = self._screened(a, diversity, guess[:, None])
        stages = self.options.stages(self.network is not None, frames=isinstance(a, RecordedFrames))
        for stage in stages[stages.index("lbfgs") + 1 :]:
            poor = self._poor(results, n_planes)
            if not poor:
                break
            if stage == "repoint":
                retried = self._repoint_stage(a, diversity, guess, poor, results)
            else:
                run = self._misell_stage if stage == "misell" else self._fallback_stage
                retried = run(a, view, diversity, guess, poor, seed_offset)
            self._keep_best(results, poor, retried, stage)
        results = self.resolve(a, diversity, results)
        seconds = (time.perf_counter() - t0) / len(a)
        for r in results:
            r.seconds = seconds
        return results
