"""L-BFGS with a strong-Wolfe line search for many independent problems at once.

Each problem runs its own L-BFGS (its own history, line search and stopping) as a
coroutine that yields the points it wants evaluated; the driver gathers the pending
points of all problems into one batch, so the expensive objective is evaluated for all
of them in one call.  The iteration is the one of torch.optim.LBFGS (Rodimkov et al. sec. 3.4: strong
Wolfe line search with cubic interpolation, Nocedal & Wright algorithms 3.5-3.6, the
two-loop recursion, stopping on the gradient's max-norm, on the change of the
objective and on the step), so one problem alone follows torch's trajectory.
Optimiser state is float64 numpy: the vectors are short (one per Zernike mode).
"""

from __future__ import annotations

from collections.abc import Callable, Generator
from dataclasses import dataclass

import numpy as np

# evaluate(problem indices (P,), points (P, M)) -> objective (P,), gradient (P, M)
BatchEvaluate = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]
Request = Generator[np.ndarray, tuple[float, np.ndarray], "Solution"]


@dataclass(frozen=True)
class LbfgsOptions:
    """Stopping criteria and line-search constants (torch.optim.LBFGS defaults, paper tolerances)."""

    max_iter: int = 500
    max_eval: int | None = None  # default 1.25 * max_iter
    tolerance_grad: float = 1e-7
    tolerance_change: float = 1e-9
    history_size: int = 100
    c1: float = 1e-4
    c2: float = 0.9
    max_ls: int = 25


@dataclass
class Solution:
    x: np.ndarray
    f: float
    evaluations: int
    iterations: int
    reason: str


def _cubic_minimum(x1, f1, g1, x2, f2, g2, bounds=None) -> float:
    """Minimiser of the cubic through (x1, f1, g1), (x2, f2, g2), clipped to bounds."""
    lo, hi = bounds if bounds is not None else (min(x1, x2), max(x1, x2))
    d1 = g1 + g2 - 3 * (f1 - f2) / (x1 - x2)
    disc = d1 * d1 - g1 * g2
    if disc < 0:
        return (lo + hi) / 2.0
    d2 = np.sqrt(disc)
    if x1 <= x2:
        t = x2 - (x2 - x1) * ((g2 + d2 - d1) / (g2 - g1 + 2 * d2))
    else:
        t = x1 - (x1 - x2) * ((g1 + d2 - d1) / (g1 - g2 + 2 * d2))
    return float(min(max(t, lo), hi))


def _line_search(x, t, d, f, g, gtd, o: LbfgsOptions):
    """Strong-Wolfe line search along d from x; a coroutine yielding trial points.

    Returns (f, g, t, evaluations) of the accepted point.
    """
    d_norm = np.abs(d).max()
    f_new, g_new = yield x + t * d
    evals, gtd_new = 1, float(g_new @ d)
    t_prev, f_prev, g_prev, gtd_prev = 0.0, f, g, gtd
    done, ls_iter = False, 0
    bracket = None
    while ls_iter < o.max_ls:
        if f_new > f + o.c1 * t * gtd or (ls_iter > 1 and f_new >= f_prev):
            bracket = [[t_prev, f_prev, g_prev, gtd_prev], [t, f_new, g_new, gtd_new]]
            break
        if abs(gtd_new) <= -o.c2 * gtd:
            bracket, done = [[t, f_new, g_new, gtd_new]], True
            break
        if gtd_new >= 0:
            bracket = [[t_prev, f_prev, g_prev, gtd_prev], [t, f_new, g_new, gtd_new]]
            break
        t_next = _cubic_minimum(t_prev, f_prev, gtd_prev, t, f_new, gtd_new, (t + 0.01 * (t - t_prev), t * 10))
        t_prev, f_prev, g_prev, gtd_prev = t, f_new, g_new, gtd_new
        t = t_next
        f_new, g_new = yield x + t * d
        evals, gtd_new, ls_iter = evals + 1, float(g_new @ d), ls_iter + 1
    if ls_iter == o.max_ls:
        bracket = [[0.0, f, g, gtd], [t, f_new, g_new, gtd_new]]
    low, high = (0, 1) if bracket[0][1] <= bracket[-1][1] else (1, 0)
    insufficient = False
    while not done and ls_iter < o.max_ls:
        (t0, f0, _, d0), (t1, f1, _, d1) = bracket
        if abs(t1 - t0) * d_norm < o.tolerance_change:
            break
        t = _cubic_minimum(t0, f0, d0, t1, f1, d1)
        lo_t, hi_t = min(t0, t1), max(t0, t1)
        eps = 0.1 * (hi_t - lo_t)
        if min(hi_t - t, t - lo_t) < eps:  # too close to an end of the bracket
            if insufficient or t >= hi_t or t <= lo_t:
                t = hi_t - eps if abs(t - hi_t) < abs(t - lo_t) else lo_t + eps
                insufficient = False
            else:
                insufficient = True
        else:
            insufficient = False
        f_new, g_new = yield x + t * d
        evals, gtd_new, ls_iter = evals + 1, float(g_new @ d), ls_iter + 1
        if f_new > f + o.c1 * t * gtd or f_new >= bracket[low][1]:
            bracket[high] = [t, f_new, g_new, gtd_new]
            low, high = (0, 1) if bracket[0][1] <= bracket[1][1] else (1, 0)
        else:
            if abs(gtd_new) <= -o.c2 * gtd:
                done = True
            elif gtd_new * (bracket[high][0] - bracket[low][0]) >= 0:
                bracket[high] = bracket[low]
            bracket[low] = [t, f_new, g_new, gtd_new]
    t, f_new, g_new, _ = bracket[low]
    return f_new, g_new, t, evals


def _minimise(x0: np.ndarray, o: LbfgsOptions) -> Request:
    """One problem's L-BFGS as a coroutine: yields points, receives (f, gradient)."""
    max_eval = o.max_eval if o.max_eval is not None else int(o.max_iter * 1.25)
    x = np.array(x0, dtype=float)
    f, g = yield x.copy()
    evals, n_iter = 1, 0
    if np.abs(g).max() <= o.tolerance_grad:
        return Solution(x, f, evals, 0, "gradient")
    steps: list[np.ndarray] = []
    grads: list[np.ndarray] = []
    rho: list[float] = []
    h_diag, d, t, g_prev, reason = 1.0, -g, 0.0, g, "max_iter"
    while n_iter < o.max_iter:
        n_iter += 1
        if n_iter > 1:
            y, s = g - g_prev, d * t
            ys = float(y @ s)
            if ys > 1e-10:
                if len(steps) == o.history_size:
                    steps.pop(0), grads.pop(0), rho.pop(0)
                steps.append(s), grads.append(y), rho.append(1.0 / ys)
                h_diag = ys / float(y @ y)
            q = -g
            alpha = [0.0] * len(steps)
            for i in range(len(steps) - 1, -1, -1):
                alpha[i] = float(steps[i] @ q) * rho[i]
                q = q - alpha[i] * grads[i]
            d = q * h_diag
            for i in range(len(steps)):
                beta = float(grads[i] @ d) * rho[i]
                d = d + (alpha[i] - beta) * steps[i]
        g_prev, f_prev = g, f
        t = min(1.0, 1.0 / np.abs(g).sum()) if n_iter == 1 else 1.0
        gtd = float(g @ d)
        if gtd > -o.tolerance_change:
            reason = "no descent"
            break
        f, g, t, ls_evals = yield from _line_search(x, t, d, f, g, gtd, o)
        x = x + t * d
        evals += ls_evals
        if n_iter == o.max_iter:
            break
        if evals >= max_eval:
            reason = "max_eval"
            break
        if np.abs(g).max() <= o.tolerance_grad:
            reason = "gradient"
            break
        if np.abs(d * t).max() <= o.tolerance_change:
            reason = "step"
            break
        if abs(f - f_prev) < o.tolerance_change:
            reason = "objective"
            break
    return Solution(x, f, evals, n_iter, reason)


def minimise_batch(evaluate: BatchEvaluate, x0: np.ndarray, options: LbfgsOptions | None = None) -> list[Solution]:
    """Minimise P independent problems from starts x0 (P, M); one batched evaluation per round."""
    o = options or LbfgsOptions()
    x0 = np.atleast_2d(np.asarray(x0, dtype=float))
    runs = [_minimise(x, o) for x in x0]
    pending = {i: next(run) for i, run in enumerate(runs)}
    solutions: list[Solution | None] = [None] * len(runs)
    while pending:
        idx = np.fromiter(pending, dtype=int, count=len(pending))
        f, g = evaluate(idx, np.stack([pending[i] for i in idx]))
        for j, i in enumerate(idx):
            try:
                pending[i] = runs[i].send((float(f[j]), np.asarray(g[j], dtype=float)))
            except StopIteration as stop:
                solutions[i] = stop.value
                del pending[i]
    return solutions  # type: ignore[return-value]
