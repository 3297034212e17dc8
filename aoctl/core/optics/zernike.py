"""Zernike polynomials in Noll ordering and normalisation (RMS = 1 over the unit pupil).

Conventions (docs/conventions.md): coefficient arrays are 0-based, index 0 = Noll j=1 (piston).
Coordinates are normalised to the pupil radius, angle theta counter-clockwise from +x.
m > 0 is the cosine term, m < 0 the sine term.  ANSI/OSA and Fringe orderings are
conversions at the edges only.
"""

from __future__ import annotations

from functools import cache
from math import factorial, isqrt, sqrt

import numpy as np

__all__ = [
    "noll_to_nm",
    "nm_to_noll",
    "ansi_to_nm",
    "nm_to_ansi",
    "fringe_to_nm",
    "nm_to_fringe",
    "noll_to_ansi_indices",
    "ansi_to_noll_indices",
    "noll_to_fringe_indices",
    "fringe_to_noll_indices",
    "noll_to_ansi",
    "ansi_to_noll",
    "noll_to_fringe",
    "fringe_to_noll",
    "normalisation",
    "radial_order",
    "noll_name",
    "zernike",
    "zernike_derivatives",
    "zernike_basis",
    "fit_zernike",
]


def _check_index(j: int, first: int) -> int:
    if isinstance(j, bool) or int(j) != j or j < first:
        raise ValueError(f"Zernike index must be an integer >= {first}, got {j!r}")
    return int(j)


def _check_nm(n: int, m: int) -> tuple[int, int]:
    n, m = int(n), int(m)
    if n < 0 or abs(m) > n or (n - abs(m)) % 2:
        raise ValueError(f"invalid Zernike (n, m) = ({n}, {m}): need |m| <= n and n - |m| even")
    return n, m


def noll_to_nm(j: int) -> tuple[int, int]:
    """Radial order n and azimuthal frequency m of Noll index j (1-based)."""
    j = _check_index(j, 1)
    n = (isqrt(8 * (j - 1) + 1) - 1) // 2
    k = j - n * (n + 1) // 2  # position in row n, 1..n+1
    parity = n % 2
    m_abs = 2 * ((k + parity) // 2) - parity
    if m_abs == 0:
        return n, 0
    return n, (m_abs if j % 2 == 0 else -m_abs)


def nm_to_noll(n: int, m: int) -> int:
    """Noll index (1-based) of (n, m)."""
    n, m = _check_nm(n, m)
    first = n * (n + 1) // 2 + 1
    for j in range(first, first + n + 1):
        if noll_to_nm(j) == (n, m):
            return j
    raise AssertionError("unreachable")  # pragma: no cover


def ansi_to_nm(j: int) -> tuple[int, int]:
    """(n, m) of ANSI/OSA index j (0-based, j = (n(n+2) + m) / 2)."""
    j = _check_index(j, 0)
    n = (isqrt(8 * j + 1) - 1) // 2
    m = 2 * j - n * (n + 2)
    return n, m


def nm_to_ansi(n: int, m: int) -> int:
    """ANSI/OSA index (0-based) of (n, m)."""
    n, m = _check_nm(n, m)
    return (n * (n + 2) + m) // 2


def fringe_to_nm(j: int) -> tuple[int, int]:
    """(n, m) of Fringe index j (0-based Wyant / University of Arizona ordering)."""
    j = _check_index(j, 0)
    # Fringe groups by q = (n + |m|)/2; group q holds 1-based indices q^2+1 .. (q+1)^2.
    j1 = j + 1
    q = isqrt(j1 - 1)
    for m_abs in range(q, -1, -1):
        n = 2 * q - m_abs
        for m in (m_abs, -m_abs) if m_abs else (0,):
            if nm_to_fringe(n, m) == j:
                return n, m
    raise AssertionError("unreachable")  # pragma: no cover


def nm_to_fringe(n: int, m: int) -> int:
    """Fringe index (0-based) of (n, m)."""
    n, m = _check_nm(n, m)
    q = (n + abs(m)) // 2
    return (1 + q) ** 2 - 2 * abs(m) + (1 if m < 0 else 0) - 1


_NAMES = {
    (0, 0): "piston",
    (1, 1): "tilt x",
    (1, -1): "tilt y",
    (2, 0): "defocus",
    (2, -2): "oblique astigmatism",
    (2, 2): "vertical astigmatism",
    (3, -1): "vertical coma",
    (3, 1): "horizontal coma",
    (3, -3): "vertical trefoil",
    (3, 3): "oblique trefoil",
    (4, 0): "primary spherical",
    (4, 2): "vertical secondary astigmatism",
    (4, -2): "oblique secondary astigmatism",
    (4, 4): "vertical quadrafoil",
    (4, -4): "oblique quadrafoil",
    (6, 0): "secondary spherical",
}


def noll_name(j: int) -> str:
    """The aberration's common name for Noll j (1-based), or "n=.., m=.." where it has none in common use."""
    n, m = noll_to_nm(j)
    return _NAMES.get((n, m), f"n={n}, m={m}")


def radial_order(j: int) -> int:
    """Radial order n of Noll index j."""
    return noll_to_nm(j)[0]


def normalisation(n: int, m: int) -> float:
    """Noll normalisation factor: sqrt(n+1) for m = 0, sqrt(2(n+1)) otherwise."""
    n, m = _check_nm(n, m)
    return sqrt(n + 1) if m == 0 else sqrt(2 * (n + 1))


# --- index list and coefficient conversions -------------------------------------------


def noll_to_ansi_indices(noll: list[int] | np.ndarray) -> list[int]:
    return [nm_to_ansi(*noll_to_nm(int(j))) for j in noll]


def ansi_to_noll_indices(ansi: list[int] | np.ndarray) -> list[int]:
    return [nm_to_noll(*ansi_to_nm(int(j))) for j in ansi]


def noll_to_fringe_indices(noll: list[int] | np.ndarray) -> list[int]:
    return [nm_to_fringe(*noll_to_nm(int(j))) for j in noll]


def fringe_to_noll_indices(fringe: list[int] | np.ndarray) -> list[int]:
    return [nm_to_noll(*fringe_to_nm(int(j))) for j in fringe]


def _reorder(coefficients: np.ndarray, targets: list[int], scale: np.ndarray) -> np.ndarray:
    c = np.asarray(coefficients, dtype=float)
    if c.ndim < 1:
        raise ValueError("coefficients must have at least one axis (modes last)")
    out = np.zeros(c.shape[:-1] + (max(targets) + 1,), dtype=float)
    out[..., targets] = c * scale
    return out


def noll_to_ansi(coefficients: np.ndarray) -> np.ndarray:
    """Noll-ordered coefficients (index 0 = j=1) -> ANSI/OSA order; same normalisation."""
    c = np.asarray(coefficients, dtype=float)
    targets = noll_to_ansi_indices(range(1, c.shape[-1] + 1))
    return _reorder(c, targets, np.ones(len(targets)))


def ansi_to_noll(coefficients: np.ndarray) -> np.ndarray:
    """ANSI/OSA coefficients (index 0 = piston) -> Noll order (index 0 = j=1)."""
    c = np.asarray(coefficients, dtype=float)
    targets = [j - 1 for j in ansi_to_noll_indices(range(c.shape[-1]))]
    return _reorder(c, targets, np.ones(len(targets)))


def noll_to_fringe(coefficients: np.ndarray) -> np.ndarray:
    """Noll coefficients -> Fringe (0-based, unnormalised polynomials), same wavefront."""
    c = np.asarray(coefficients, dtype=float)
    nms = [noll_to_nm(j) for j in range(1, c.shape[-1] + 1)]
    targets = [nm_to_fringe(n, m) for n, m in nms]
    return _reorder(c, targets, np.array([normalisation(n, m) for n, m in nms]))


def fringe_to_noll(coefficients: np.ndarray) -> np.ndarray:
    """Fringe coefficients (0-based, unnormalised) -> Noll coefficients, same wavefront."""
    c = np.asarray(coefficients, dtype=float)
    nms = [fringe_to_nm(j) for j in range(c.shape[-1])]
    targets = [nm_to_noll(n, m) - 1 for n, m in nms]
    return _reorder(c, targets, np.array([1.0 / normalisation(n, m) for n, m in nms]))


# --- evaluation -----------------------------------------------------------------------


@cache
def _radial_terms(n: int, m_abs: int) -> tuple[tuple[float, int], ...]:
    """(coefficient, power) pairs of the radial polynomial R_n^|m|(rho)."""
    terms = []
    for k in range((n - m_abs) // 2 + 1):
        c = (
            (-1) ** k
            * factorial(n - k)
            / (factorial(k) * factorial((n + m_abs) // 2 - k) * factorial((n - m_abs) // 2 - k))
        )
        terms.append((float(c), n - 2 * k))
    return tuple(terms)


def _radial(n: int, m_abs: int, rho: np.ndarray, kind: str = "value") -> np.ndarray:
    """R(rho), dR/drho ("deriv") or R(rho)/rho ("over_rho", finite for m >= 1)."""
    out = np.zeros_like(rho)
    for c, p in _radial_terms(n, m_abs):
        if kind == "value":
            out += c * rho**p
        elif kind == "deriv":
            if p > 0:
                out += c * p * rho ** (p - 1)
        elif kind == "over_rho":
            if p > 0:
                out += c * rho ** (p - 1)
        else:  # pragma: no cover
            raise ValueError(kind)
    return out


def _angular(m: int, theta: np.ndarray, derivative: bool = False) -> np.ndarray:
    ma = abs(m)
    if m == 0:
        return np.zeros_like(theta) if derivative else np.ones_like(theta)
    if m > 0:
        return -ma * np.sin(ma * theta) if derivative else np.cos(ma * theta)
    return ma * np.cos(ma * theta) if derivative else np.sin(ma * theta)


def zernike(j: int, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Noll Zernike j at normalised coordinates (x, y); defined everywhere, meant for rho <= 1."""
    n, m = noll_to_nm(j)
    x, y = np.asarray(x, float), np.asarray(y, float)
    rho, theta = np.hypot(x, y), np.arctan2(y, x)
    return normalisation(n, m) * _radial(n, abs(m), rho) * _angular(m, theta)


def zernike_derivatives(j: int, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Analytic (dZ/dx, dZ/dy) of Noll Zernike j, per unit of normalised (radius = 1) coordinate."""
    n, m = noll_to_nm(j)
    x, y = np.asarray(x, float), np.asarray(y, float)
    rho, theta = np.hypot(x, y), np.arctan2(y, x)
    ma = abs(m)
    dr = _radial(n, ma, rho, "deriv")
    ang, dang = _angular(m, theta), _angular(m, theta, derivative=True)
    # R/rho is only needed where the angular part varies (m != 0), and is finite there.
    r_over = _radial(n, ma, rho, "over_rho") if ma else np.zeros_like(rho)
    c, s = np.cos(theta), np.sin(theta)
    norm = normalisation(n, m)
    dzdx = norm * (dr * c * ang - r_over * s * dang)
    dzdy = norm * (dr * s * ang + r_over * c * dang)
    return dzdx, dzdy


def zernike_basis(n_modes: int, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Modes j = 1..n_modes evaluated at (x, y); shape (n_modes, *x.shape)."""
    if n_modes < 1:
        raise ValueError(f"n_modes must be >= 1, got {n_modes}")
    return np.stack([zernike(j, x, y) for j in range(1, n_modes + 1)])


def fit_zernike(wavefront: np.ndarray, mask: np.ndarray, n_modes: int, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Least-squares Noll coefficients (waves) of `wavefront` over the pixels where mask is true.

    `wavefront` may carry leading batch axes (..., H, W); x, y are the normalised
    coordinates of the (H, W) grid.  Returns (..., n_modes).
    """
    mask = np.asarray(mask, bool)
    w = np.asarray(wavefront, float)
    if w.shape[-2:] != mask.shape:
        raise ValueError(f"wavefront grid {w.shape[-2:]} does not match mask {mask.shape}")
    if mask.sum() < n_modes:
        raise ValueError(f"{int(mask.sum())} pupil pixels cannot determine {n_modes} modes")
    basis = zernike_basis(n_modes, x[mask], y[mask]).T  # (P, n_modes)
    values = w[..., mask]  # (..., P)
    if not np.all(np.isfinite(values)):
        raise ValueError("wavefront holds NaN or inf inside the pupil")
    sol, *_ = np.linalg.lstsq(basis, values.reshape(-1, values.shape[-1]).T, rcond=None)
    return sol.T.reshape(values.shape[:-1] + (n_modes,))
