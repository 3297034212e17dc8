"""Registration by the spot's shape, for a mirror whose tip/tilt comes with coma.

A bimorph that keeps little tip/tilt of its own makes its tilt with coma, and the coma moves and skews
the spot as well: the tilt probes' map is then not the camera's (registration.py refuses it as skewed or
not rigid), and a plate with no tilt of its own has no tilt probes at all. Astigmatism such a mirror
makes easily, and on a defocused plane astigmatism stretches the spot along its own axes: at defocus d, a
waves of Noll 6 (cos 2 theta) widen the spot along x and narrow it along y in proportion to d a, Noll 5
(sin 2 theta) along the diagonals. The spin-2 part of the spot's second moments, (<X^2 - Y^2>, <2 X Y>),
therefore turns by twice the camera's turn, changes handedness with a mirrored camera, and scales as 1 /
pixel_scale^2:

    R = Rot(2 theta) F (s_model / s)^2 R_model,   F = diag(1, -1) for a mirrored camera, else 1,

with R (2, 2) the camera's response (px^2 per wave of Noll 6, Noll 5, as the WFS saw them made) and
R_model the model's, rendered for the same probes within the same window at pixel scale s_model.  Probes
of both signs on planes of both defocus signs cancel what is common to them: the geometric moments'
terms in the unknown aberration are free of d or free of a, so only the window's truncation is left of it.

A spin-2 shape fixes the turn modulo 180 deg.  Coma probes on the in-focus plane choose the half: the
flare of Noll 8 and 7 points along x and y, and the spin-1 third moment (<X r^2>, <Y r^2>) turns once with
the camera, against the model's rendered for the coma the WFS saw made.  Neither needs the mirror's own
tip/tilt: a plate with none registers too (docs/decisions.md).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch

from aoctl.core.optics.imaging import PhaseDiversityModel

from .diversity_check import CENTRE_PASSES, border_mean, window, windowed_centroid
from .diversity_check import window_radius_px as _window_radius_px
from .registration import MIN_PROBE_WAVES, FocalRegistration, RegistrationError, probe_stroke, spot_centre

# Tilt probes carrying more than this many waves of other modes per wave of tilt (a plate whose tilt comes with
# coma) register by shapes: not tuned; the weak-tilt plate's probes carry 0.68-0.72 (bench variant seeds 121,
# 122), the default and free plates' 0.001-0.014 (seeds 100, 101)
COUPLED_SHARE = 0.1
SHAPE_PROBE_WAVES = 0.3  # Noll 5/6 and 7/8 amplitude of the shape and coma probes: not tuned
MIN_SHAPE_WAVES = 0.1  # the least astigmatism a shape probe may make (waves): below it, refused by name
SHAPE_PROBE_ORDER = ((5, 1.0), (5, -1.0), (4, 1.0), (4, -1.0))  # (Noll index from 0, sign): +- Noll 6, +- Noll 5
COMA_PROBE_ORDER = ((7, 1.0), (7, -1.0), (6, 1.0), (6, -1.0))  # +- Noll 8 (x), +- Noll 7 (y), on the in-focus plane
# A shape registration is refused beyond this: the camera's spin-2 response not a turned (and mirrored) scaled
# copy of the model's, as a share of its size (registration.MAX_SHEAR's job).  Not tuned
MAX_SHAPE_MISFIT = 0.1
# The moments' window: registration.WINDOW_MARGIN_LAMBDA_D's super-Gaussian with this margin beyond the
# defocused spot's geometric radius, within the frame.  Chosen on the default bench, seed 5 (the pixel scale
# read 0.264 at 4 lambda/D, 0.255 at 10, for 0.25: the window truncates the halo the unknown aberration makes)
WINDOW_MARGIN_LAMBDA_D = 10.0
# The coma probes must choose the turn's half clearly: the cosine between their spin-1 response and the one the
# chosen turn predicts from the model's, at least this.  Not tuned
MIN_BRANCH_COSINE = 0.5
MIN_FLARE_SHARE = 0.3  # and its size within this share and its inverse of the model's.  Not tuned
SCALE_RANGE = (1 / 3, 3.0)  # the pixel scales, over the configured one, a shape registration may find
SCALE_PASSES = 4  # the pixel scale: the model rendered at the last estimate this many times


def _windowed_centre(f: np.ndarray, yy: np.ndarray, xx: np.ndarray, radius_px: float):
    """(window, row, col, flux) of a background-free image: the window about its windowed centroid
    (diversity_check.windowed_centroid, CENTRE_PASSES), the flux within it and the centroid it gives.
    ValueError when there is no light in the window."""
    what = "a shape probe's frame"
    cy, cx = windowed_centroid(f, yy, xx, radius_px, CENTRE_PASSES, what)
    wt = window(yy, xx, cy, cx, radius_px)
    flux = float((wt * f).sum())
    if not flux > 0:
        raise ValueError(f"{what} has no light above its background")
    return wt, float((wt * f * yy).sum()) / flux, float((wt * f * xx).sum()) / flux, flux


def _moments(images: np.ndarray, radius_px: float, terms: Callable[[np.ndarray, np.ndarray], tuple]) -> np.ndarray:
    """(K, 2) the windowed means of the pair `terms(x, y)` (px from each spot's windowed centroid, x along
    columns) over each image (K, H, W), weighted by `window`, the frame's border mean taken off.  ValueError
    when an image has no light in its window."""
    img = np.asarray(images, float)
    h, w = img.shape[-2:]
    yy, xx = np.mgrid[0:h, 0:w]
    rows = []
    for f in img:
        f = f - border_mean(f)
        wt, cy, cx, flux = _windowed_centre(f, yy, xx, radius_px)
        rows.append([float((wt * f * t).sum()) / flux for t in terms(xx - cx, yy - cy)])
    return np.array(rows, float).reshape(len(img), 2)


def spin2_moments(images: np.ndarray, radius_px: float) -> np.ndarray:
    """(K, 2) px^2: (<X^2 - Y^2>, <2 X Y>) of each image (K, H, W) about its windowed centroid, X along
    columns, weighted by w = exp(-(r/R)^4 / 2) with R = `radius_px`, the frame's border mean taken off.
    ValueError when an image has no light in its window."""
    return _moments(images, radius_px, lambda x, y: (x * x - y * y, 2 * x * y))


def companion_share(tilt_probes: list[np.ndarray]) -> float | None:
    """Waves of other modes (Noll 4 on) per wave of tip/tilt the planned tilt probes carry at the most; None
    where one has no tilt to speak of."""
    if min(float(np.linalg.norm(p[1:3])) for p in tilt_probes) < 1e-6:
        return None
    return max(float(np.linalg.norm(p[3:]) / np.linalg.norm(p[1:3])) for p in tilt_probes)


def registers_by_shapes(tilt_probes: list[np.ndarray]) -> bool:
    """Whether a mirror whose planned tilt probes (planning.tilt_probes) are these registers by shapes: their
    tilt under MIN_PROBE_WAVES, or carrying more than COUPLED_SHARE of other shapes per wave."""
    share = companion_share(tilt_probes)
    return share is None or share > COUPLED_SHARE or float(np.min(probe_stroke(tilt_probes))) < MIN_PROBE_WAVES


def spin1_moments(images: np.ndarray, radius_px: float) -> np.ndarray:
    """(K, 2) px^3: (<X r^2>, <Y r^2>) of each image (K, H, W) about its windowed centroid, weighted and
    background-free as spin2_moments: the direction a comatic flare points, turned with the camera."""
    return _moments(images, radius_px, lambda x, y: (x * (x * x + y * y), y * (x * x + y * y)))


def coma_response(moments: np.ndarray, made: np.ndarray) -> np.ndarray:
    """(2, 2) px^3 per wave: columns the spin-1 moments' change per wave of Noll 8 and Noll 7 the WFS saw made,
    from coma probes in COMA_PROBE_ORDER (moments (4, 2), made (4, N) Noll j = 1..N)."""
    columns = []
    for plus, minus in ((0, 1), (2, 3)):
        j = COMA_PROBE_ORDER[plus][0]
        columns.append((moments[plus] - moments[minus]) / (made[plus, j] - made[minus, j]))
    return np.column_stack(columns)


def response(moments: np.ndarray, made: np.ndarray, defocus_signs: np.ndarray) -> np.ndarray:
    """(2, 2) px^2 per wave: columns the spin-2 moments' change per wave of Noll 6 and Noll 5 the WFS saw made,
    from probes in SHAPE_PROBE_ORDER on each defocus plane (moments (P, 4, 2), made (P, 4, N) Noll j = 1..N,
    defocus_signs (P,) +-1): each plane's +- difference, signed by its defocus and averaged over planes."""
    columns = []
    for pair in ((0, 1), (2, 3)):
        j = SHAPE_PROBE_ORDER[pair[0]][0]
        per_plane = []
        for plane, sign in enumerate(defocus_signs):
            plus, minus = pair
            amount = made[plane, plus, j] - made[plane, minus, j]
            per_plane.append(sign * (moments[plane, plus] - moments[plane, minus]) / amount)
        columns.append(np.mean(per_plane, axis=0))
    return np.column_stack(columns)


def model_images(made: np.ndarray, shape: tuple[int, int], pixel_scale: float) -> np.ndarray:
    """(K, H, W) the model's images of the wavefronts the WFS saw made (`made` (K, N), Noll j = 1..N in
    waves, no other aberration) at `pixel_scale` (lambda F/D per px) in frames of `shape`."""
    model = PhaseDiversityModel(made.shape[-1], 128, shape, pixel_scale)
    with torch.no_grad():
        c = torch.as_tensor(made, dtype=torch.float32)
        return model.intensity(c, np.zeros(1))[:, 0].double().cpu().numpy()


def model_response(made: np.ndarray, defocus_signs: np.ndarray, shape: tuple[int, int], pixel_scale: float,
                   radius_px: float) -> np.ndarray:  # fmt: skip
    """response() of the model's images (model_images) of the shape probes the WFS saw made, px^2 per wave."""
    p, k, n = made.shape
    images = model_images(made.reshape(p * k, n), shape, pixel_scale)
    return response(spin2_moments(images, radius_px).reshape(p, k, 2), made, defocus_signs)


def shape_stroke(coma_probes: list[np.ndarray], shape_probes: np.ndarray) -> float:
    """The least wave of its own mode any planned probe makes (COMA_PROBE_ORDER, SHAPE_PROBE_ORDER)."""
    made = [sign * float(p[j]) for p, (j, sign) in zip(coma_probes, COMA_PROBE_ORDER, strict=True)]
    for plane in shape_probes:
        made += [sign * float(p[j]) for p, (j, sign) in zip(plane, SHAPE_PROBE_ORDER, strict=True)]
    return min(made)


def window_radius_px(defocus_waves: float, pixel_scale: float, shape: tuple[int, int]) -> float:
    """R (px) of the moments' window on planes at +-`defocus_waves` of Z_4: diversity_check.window_radius_px
    with this module's WINDOW_MARGIN_LAMBDA_D."""
    return _window_radius_px(defocus_waves, pixel_scale, shape, WINDOW_MARGIN_LAMBDA_D)


def _rotation(angle_rad: float) -> np.ndarray:
    return np.array([[math.cos(angle_rad), -math.sin(angle_rad)], [math.sin(angle_rad), math.cos(angle_rad)]])


class ShapeFit:
    """The camera's turn (mod 180 deg), mirroring and pixel scale from the shape probes' responses: `seen`
    (camera px^2 per wave) against `model` (px^2 per wave at `model_scale` lambda F/D per px)."""

    def __init__(self, seen: np.ndarray, model: np.ndarray, model_scale: float) -> None:
        q = seen @ np.linalg.inv(model)  # Rot(2 theta) F (model_scale / s)^2
        self.flipped = bool(np.linalg.det(q) < 0)
        turned = q @ (np.diag([1.0, -1.0]) if self.flipped else np.eye(2))  # Rot(2 theta) x size
        size = max(math.sqrt(abs(np.linalg.det(q))), 1e-12)  # a spot that did not stretch: a scale out of range
        self.pixel_scale = model_scale / math.sqrt(size)
        twice = math.atan2(turned[1, 0] - turned[0, 1], turned[0, 0] + turned[1, 1])
        self.turn_deg = math.degrees(twice) / 2
        nearest = size * _rotation(twice)
        self.misfit = float(np.linalg.norm(turned - nearest) / np.linalg.norm(nearest))
        # each axis's own scale (s ~ size^-1/2): half their spread, a rough standard error of the mean's
        singular = np.maximum(np.linalg.svd(q, compute_uv=False), 1e-12)
        self.scale_uncertainty = float(abs(singular[1] ** -0.5 - singular[0] ** -0.5) / 2 * math.sqrt(size))

    def transform(self, half_turn: bool) -> np.ndarray:
        """(2, 2) camera px per lambda/D (FocalRegistration.transform) for the turn, or the turn + 180 deg."""
        rot = _rotation(math.radians(self.turn_deg + (180.0 if half_turn else 0.0)))
        return rot @ (np.diag([-1.0, 1.0]) if self.flipped else np.eye(2)) / self.pixel_scale


def fit_shapes(
    images: np.ndarray, made: np.ndarray, defocus_signs: np.ndarray, defocus_waves: float, start_scale: float
) -> ShapeFit:
    """The ShapeFit of the shape probes' camera frames `images` (P, 4, H, W), in SHAPE_PROBE_ORDER on planes of
    defocus sign `defocus_signs` (P,), for the probes the WFS saw made (`made` (P, 4, N), Noll j = 1..N,
    waves); the model rendered at the scale found SCALE_PASSES times from `start_scale`, the window fixed in
    camera px (from `start_scale`) for data and model alike."""
    p, k, h, w = images.shape
    radius = window_radius_px(defocus_waves, start_scale, (h, w))
    seen = response(spin2_moments(images.reshape(p * k, h, w), radius).reshape(p, k, 2), made, defocus_signs)
    scale, fit = start_scale, None
    for _ in range(SCALE_PASSES):
        fit = ShapeFit(seen, model_response(made, defocus_signs, (h, w), scale, radius), scale)
        scale = fit.pixel_scale
        if not SCALE_RANGE[0] <= scale / start_scale <= SCALE_RANGE[1]:
            break  # measure_by_shapes refuses it: a model rendered there has nothing to say
    return fit


def branch(fit: ShapeFit, seen: np.ndarray, model: np.ndarray) -> tuple[bool, float, float]:
    """Which half of the turn the coma probes choose, True for the turn + 180 deg, from their spin-1 response
    `seen` (camera px^3 per wave, coma_response) against the model's rendered at the fit's pixel scale
    (`model`): a vector moment, so the camera's is Rot(theta) F the model's, F = diag(-1, 1) for a mirrored
    camera.  And the cosine between the two, and the size of the seen response over the model's."""
    predicted = fit.transform(False) * fit.pixel_scale @ model
    dot = float(np.sum(predicted * seen))
    size = float(np.linalg.norm(predicted))
    cosine = dot / max(size * float(np.linalg.norm(seen)), 1e-12)
    return dot < 0, abs(cosine), float(np.linalg.norm(seen)) / max(size, 1e-12)


def measure_by_shapes(
    image_at: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
    frame_shape: tuple[int, int],
    now: float,
    coma_probes: list[np.ndarray],
    shape_probes: np.ndarray,
    defocus_signs: np.ndarray,
    defocus_waves: float,
    start_scale: float,
) -> FocalRegistration:
    """Register from `image_at(delta)`: the focal image (camera px) with the loop holding the base reference
    plus `delta` (Noll j = 1.., waves; the base at zeros), and the Noll coefficients j = 1..N (waves) the WFS
    measured there.  The base gives the spot's place; `shape_probes` (P, 4, N: SHAPE_PROBE_ORDER on planes of
    defocus sign `defocus_signs`, at +-`defocus_waves`) the turn modulo 180 deg, the mirroring and the pixel
    scale, from `start_scale` (lambda F/D per px); `coma_probes` (COMA_PROBE_ORDER, in focus) the turn's half.
    RegistrationError when the shapes do not fit a turned camera or the coma does not choose the half."""
    image, _ = image_at(np.zeros(3))
    base = spot_centre(image)
    comas, coma_made = zip(*(image_at(delta) for delta in coma_probes), strict=True)
    p, k, _ = shape_probes.shape
    shots = [image_at(delta) for delta in shape_probes.reshape(p * k, -1)]
    images = np.array([i for i, _ in shots], float).reshape(p, k, *image.shape)
    mades = np.array([m for _, m in shots], float).reshape(p, k, -1)
    coma_made = np.array(coma_made, float)
    try:
        fit = fit_shapes(images, mades, np.asarray(defocus_signs, float), defocus_waves, start_scale)
        in_range = SCALE_RANGE[0] <= fit.pixel_scale / start_scale <= SCALE_RANGE[1]
        if in_range:
            radius = window_radius_px(0.0, fit.pixel_scale, image.shape)
            seen = coma_response(spin1_moments(np.array(comas, float), radius), coma_made)
            model = coma_response(spin1_moments(model_images(coma_made, image.shape, fit.pixel_scale), radius),
                                  coma_made)  # fmt: skip
    except ValueError as error:
        raise RegistrationError(f"focal registration by shape probes: {error}: is the spot on the camera?") from error
    if not in_range:
        raise RegistrationError(
            f"focal registration by shape probes: the spot stretched under astigmatism as a camera at "
            f"{fit.pixel_scale:.3g} lambda F/D per pixel would see it, against {start_scale:g} configured: did "
            "the focal camera see the mirror's shapes at all?"
        )
    if fit.misfit > MAX_SHAPE_MISFIT:
        raise RegistrationError(
            f"focal registration by shape probes: the spot's stretch under astigmatism is not a turned copy of the "
            f"model's (misfit {fit.misfit:.2f}, limit {MAX_SHAPE_MISFIT}): is it saturated or clipped, or does the "
            "focal camera see another pupil than the WFS?"
        )
    half, cosine, share = branch(fit, seen, model)
    if cosine < MIN_BRANCH_COSINE or not MIN_FLARE_SHARE <= share <= 1 / MIN_FLARE_SHARE:
        raise RegistrationError(
            f"focal registration by shape probes: the spot's flare under coma does not say which way up the camera "
            f"is (cosine {cosine:.2f} with the model's, needs {MIN_BRANCH_COSINE}; {share:.2f} of its size): "
            "without registration, register_focal = false and a focal camera aligned to the WFS"
        )
    return FocalRegistration(
        px_per_wave=tuple(map(tuple, (4.0 * fit.transform(half)).tolist())),
        centre_px=(float(base[0]), float(base[1])),
        frame_shape=(int(frame_shape[0]), int(frame_shape[1])),
        asymmetry=fit.misfit,
        scale_uncertainty=fit.scale_uncertainty,
        method="shapes",
        time=now,
    )
