"""Registration of the focal camera against the mirror: measured through the loop, never configured.

The loop holds the reference plus known tip and tilt (Noll 2 and 3, both signs); a pure tilt moves
the focal image rigidly, so the spot's displacement per wave gives the camera's map from the WFS's
frame to its pixels: flip, rotation and pixel scale (lambda F/D per pixel, in the WFS's waves).
Frames are then resampled into the canonical frame the models expect (docs/conventions.md: Noll 2
moves light towards larger column index, Noll 3 towards larger row index, `pixel_scale` lambda F/D
per pixel, the spot at pixel (H // 2, W // 2)), so the estimate and the reference share one frame.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from aoctl.core.errors import AoctlError
from calibration.preprocess import background_level

from .frame_stack import BORDER_PX

PROBE_WAVES = 0.5  # Noll 2/3 amplitude of the probes: a 2 lambda/D move, well inside any focal frame
PROBES = 5  # images measure() takes: the base, then the probes in PROBE_ORDER
PROBE_ORDER = ((1, 1.0), (1, -1.0), (2, 1.0), (2, -1.0))  # (Noll index from 0, sign): +- Noll 2, then +- Noll 3
# The least tilt probe registration asks of a mirror that cannot make PROBE_WAVES within its limits (under it, it
# goes by shapes, shape_registration.py): not tuned, a 0.4 lambda/D move (1.6 px at 0.25 lambda F/D per pixel),
# where a 64-frame mean's wander is 0.025 lambda/D
MIN_PROBE_WAVES = 0.1
# A registration is refused beyond these: the + and - probes not symmetric about the base (the image did
# not move rigidly: saturation, clipping, a spot lost), or the map not a rotation (a shear: the camera does
# not see the beam the WFS sees)
MAX_ASYMMETRY = 0.1
MAX_SHEAR = 0.1
# Within these of a signed permutation at the nominal scale, frames are mapped pixel for pixel (exact)
SNAP_SCALE = 0.02
SNAP_DEG = 1.0
SPOT_RADIUS_PX = 24  # the spot's light is summed this far from its peak: 6 lambda/D at 0.25 lambda F/D per px


class RegistrationError(AoctlError):
    """The focal camera's map to the mirror could not be measured well enough to calibrate with."""


class FocalRegistration(BaseModel):
    """The focal camera seen from the WFS: spot displacement per wave of Noll 2 and 3, and the spot's place."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    px_per_wave: tuple[tuple[float, float], tuple[float, float]] = Field(
        description="[[d col / d a2, d col / d a3], [d row / d a2, d row / d a3]], camera px per wave (Noll RMS)"
    )
    centre_px: tuple[float, float] = Field(description="(row, col) of the spot at the base reference, camera px")
    frame_shape: tuple[int, int] = Field(description="the camera frame it was measured on, (rows, cols)")
    asymmetry: float = Field(description="the largest misfit of a probe's move / the largest move: 0 for a rigid one")
    scale_uncertainty: float | None = Field(
        None,
        description="the standard error of pixel_scale from the probes' misfit, as a share of it (None: measured "
        "before it was kept)",
    )
    companion_share: float | None = Field(
        None,
        description="waves of other modes (coma) per wave of tilt the tip/tilt probes carried (None: not recorded, "
        "or probes with no tilt); above COUPLED_SHARE (shape_registration.py) the spot moves with the coma as "
        "well, and the registration goes by shapes",
    )
    method: Literal["tilt", "shapes"] = Field(
        "tilt",
        description="what measured the map: tilt, the spot's moves on tip/tilt probes; shapes, its stretch "
        "under astigmatism on defocused planes and its flare under coma (shape_registration.py)",
    )
    time: float = Field(0.0, description="when it was measured, s since the epoch")

    @property
    def transform(self) -> np.ndarray:
        """(2, 2) camera px per lambda/D of spot motion in (x = col, y = row): a Noll 2 of a waves moves the
        spot 4 a lambda/D along +x (docs/conventions.md)."""
        return np.asarray(self.px_per_wave, float) / 4.0

    @property
    def similarity(self) -> np.ndarray:
        """(2, 2) the rotation (and flip) times one scale nearest `transform`: what a camera of square pixels
        can be.  The rest (unequal axes, shear, up to MAX_SHEAR) comes from the probes: a bimorph's tip/tilt
        carries coma, and a focal path that sees the mirror off-centre turns that coma into tilt."""
        u, _, vt = np.linalg.svd(self.transform)
        return (u @ vt) / self.pixel_scale

    @property
    def flipped(self) -> bool:
        return bool(np.linalg.det(self.transform) < 0)

    @property
    def pixel_scale(self) -> float:
        """lambda F/D per camera pixel (the mean of the two axes)."""
        return 1.0 / math.sqrt(abs(np.linalg.det(self.transform)))

    @property
    def rotation_deg(self) -> float:
        """The camera's turn (x towards y), after taking out the flip of x."""
        t = self.transform @ (np.diag([-1.0, 1.0]) if self.flipped else np.eye(2))
        return math.degrees(math.atan2(t[1, 0], t[0, 0]))

    @property
    def shear(self) -> float:
        """How far the map is from a rotation: the ratio of its singular values, minus 1."""
        s = np.linalg.svd(self.transform, compute_uv=False)
        return float(s[0] / s[1] - 1.0)

    def summary(self) -> str:
        row, col = self.centre_px
        return (
            f"focal camera: {'mirrored, ' if self.flipped else ''}turned {self.rotation_deg:+.1f} deg, "
            f"{self.pixel_scale:.3f} lambda F/D per pixel, spot at ({row:.1f}, {col:.1f}) px"
            + (" (by shape probes)" if self.method == "shapes" else "")
        )

    def differs_from(self, other: FocalRegistration) -> str | None:
        """What changed beyond the snapping tolerances since `other`, or None."""
        changes = []
        if self.flipped != other.flipped:
            changes.append("mirrored" if self.flipped else "no longer mirrored")
        turn = (self.rotation_deg - other.rotation_deg + 180) % 360 - 180
        if abs(turn) > SNAP_DEG:
            changes.append(f"turned {turn:+.1f} deg")
        if abs(self.pixel_scale / other.pixel_scale - 1) > SNAP_SCALE:
            changes.append(f"pixel scale {other.pixel_scale:.3f} -> {self.pixel_scale:.3f}")
        return ", ".join(changes) or None


def spot_centre(image: np.ndarray, radius_px: float = SPOT_RADIUS_PX) -> np.ndarray:
    """(row, col) of a focal spot: centre of gravity of the background-free image within `radius_px` of its
    brightest pixel (px, pixel (0, 0) centred at 0).  The whole light, not only the core: by the centroid
    theorem it moves with the wavefront's mean gradient, which is what the WFS measures, even where the
    mirror's change also makes shapes finer than the lenslets that reshape the core."""
    f = np.asarray(image, float)
    f = f - background_level(f, BORDER_PX)
    peak = np.unravel_index(np.argmax(f), f.shape)
    rows, cols = np.arange(f.shape[0]), np.arange(f.shape[1])
    near = np.hypot(rows[:, None] - peak[0], cols[None, :] - peak[1]) <= radius_px
    f = np.where(near, f, 0.0)
    total = f.sum()
    if not total > 0:
        raise RegistrationError("focal registration: no spot in the frame")
    return np.array([f.sum(axis=1) @ rows, f.sum(axis=0) @ cols]) / total


def _pixel_scale(a: np.ndarray) -> float:
    """lambda F/D per camera pixel of a fitted map a (tilts @ a = moves, px per wave)."""
    return 1.0 / math.sqrt(abs(np.linalg.det(a / 4.0)))


def _scale_uncertainty(tilts: np.ndarray, moves: np.ndarray, a: np.ndarray) -> float:
    """The standard error of the fitted map's pixel scale, as a share of it: the least-squares covariance of
    `a` from the residuals of moves = tilts @ a (4 probes x 2 axes, 4 parameters), carried through the
    scale to first order.  The misfit counts noise and whatever makes the spot's move not rigid alike; with
    4 probes it is a rough standard error (2 degrees of freedom), right on average."""
    residual = moves - tilts @ a
    # every move is a probe's position less the base's: the base's error is common to all four, and with
    # probes of both signs it leaves `a` alone, so it is taken out of the misfit (one more parameter per axis)
    residual -= residual.mean(axis=0)
    variance = float(np.sum(residual**2)) / (residual.size - a.size - residual.shape[1])
    inverse = np.linalg.inv(tilts.T @ tilts)  # the covariance of each column of a, per unit variance
    scale = _pixel_scale(a)
    total = 0.0
    for column in range(a.shape[1]):
        gradient = np.zeros(a.shape[0])
        for row in range(a.shape[0]):
            step = np.zeros_like(a)
            step[row, column] = 1e-6 * max(float(np.abs(a).max()), 1.0)
            gradient[row] = (_pixel_scale(a + step) - _pixel_scale(a - step)) / (2 * step[row, column])
        total += variance * float(gradient @ inverse @ gradient)
    return math.sqrt(total) / scale


def pure_probes(waves: float = PROBE_WAVES) -> list[np.ndarray]:
    """The four probes of a mirror with tilt stroke of its own: `waves` of Noll 2 and 3 each way (PROBE_ORDER),
    as Noll j = 1..3 changes (waves)."""
    out = []
    for j, sign in PROBE_ORDER:
        delta = np.zeros(3)
        delta[j] = sign * waves
        out.append(delta)
    return out


def probe_directions() -> list[np.ndarray]:
    """The unit (Noll 2, Noll 3) direction of each probe, in PROBE_ORDER."""
    return [sign * np.eye(2)[j - 1] for j, sign in PROBE_ORDER]


def probe_stroke(probes: list[np.ndarray]) -> np.ndarray:
    """(4,) waves: the tilt each probe (PROBE_ORDER) makes in its own direction."""
    return np.array([sign * float(p[j]) for p, (j, sign) in zip(probes, PROBE_ORDER, strict=True)])


def measure(
    image_at: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
    frame_shape: tuple[int, int],
    now: float,
    probes: list[np.ndarray] | None = None,
) -> FocalRegistration:
    """Register from `image_at(delta)`: the focal image (camera px) with the loop holding the base reference
    plus `delta` (Noll j = 1.. in waves, as long as the probes; the base at zeros), and the tip/tilt (Noll
    2, 3, waves) the WFS measured there; `probes` (PROBE_ORDER; default pure_probes()) the changes asked.
    The spot's motion is fitted against what the WFS saw the mirror make, not against what was asked (a
    loop that has not fully converged still registers right).  RegistrationError when the spot did not
    move rigidly or the map is not a rotation."""
    probes = pure_probes() if probes is None else probes
    probe = float(np.min(np.abs(probe_stroke(probes))))
    image, tilt0 = image_at(np.zeros_like(probes[0]))
    base = spot_centre(image)
    moves, tilts = [], []
    for delta in probes:
        image, tilt = image_at(delta)
        moves.append(spot_centre(image)[::-1] - base[::-1])  # (d col, d row)
        tilts.append(np.asarray(tilt, float) - tilt0)
    moves, tilts = np.array(moves), np.array(tilts)  # (4, 2) each
    if np.linalg.matrix_rank(tilts, tol=0.1 * probe) < 2:
        made = float(np.abs(tilts).max(initial=0.0))
        raise RegistrationError(
            f"focal registration: the WFS saw at most {made:.3f} waves of the {probe:g} waves tip/tilt probes: "
            "is the loop closed, and can this mirror make tip/tilt? (without: register_focal = false, and an "
            "aligned focal camera at calibration.pixel_scale)"
        )
    a, *_ = np.linalg.lstsq(tilts, moves, rcond=None)  # moves = tilts @ a: a.T is px per wave
    span = np.linalg.norm(moves, axis=1).max()
    if span < 1e-6:
        raise RegistrationError("focal registration: the spot did not move with tip/tilt")
    asymmetry = float(np.linalg.norm(moves - tilts @ a, axis=1).max() / span)
    reg = FocalRegistration(
        px_per_wave=tuple(map(tuple, a.T.tolist())),
        centre_px=(float(base[0]), float(base[1])),
        frame_shape=(int(frame_shape[0]), int(frame_shape[1])),
        asymmetry=asymmetry,
        scale_uncertainty=_scale_uncertainty(tilts, moves, a),
        time=now,
    )
    if reg.asymmetry > MAX_ASYMMETRY:
        raise RegistrationError(
            f"focal registration: the spot did not move in proportion to tip/tilt (misfit {reg.asymmetry:.2f}, "
            f"limit {MAX_ASYMMETRY}): is it saturated, clipped at the frame's edge or lost?"
        )
    if reg.shear > MAX_SHEAR:
        raise RegistrationError(
            f"focal registration: tip and tilt move the spot by unequal or skewed amounts (shear {reg.shear:.2f}, "
            f"limit {MAX_SHEAR}): the focal camera does not see the beam the WFS sees"
        )
    return reg


class CanonicalFrames:
    """Camera frames -> the canonical frame (shape, pixel_scale) the models use, by the registration."""

    def __init__(self, registration: FocalRegistration, shape: tuple[int, int], pixel_scale: float) -> None:
        self.registration, self.shape, self.pixel_scale = registration, (int(shape[0]), int(shape[1])), pixel_scale
        t = registration.similarity * pixel_scale  # camera px per canonical px, (x, y)
        turn = registration.rotation_deg
        quarter = round(turn / 90.0)
        self.exact = bool(
            abs(turn - 90.0 * quarter) < SNAP_DEG and abs(registration.pixel_scale / pixel_scale - 1) < SNAP_SCALE
        )
        if self.exact:  # a signed permutation at the nominal scale: whole pixels, no interpolation
            t = np.round(t / np.sqrt(abs(np.linalg.det(t))))
        h, w = self.shape
        centre = np.array(registration.centre_px[::-1])  # (x, y) camera px of the canonical axis
        if self.exact:
            centre = np.round(centre)
        # camera (x, y) = centre + t @ ((x, y) - (w // 2, h // 2)) for canonical pixel (x, y)
        self._map = np.concatenate([t, (centre - t @ np.array([w // 2, h // 2]))[:, None]], axis=1)

    def __call__(self, frames: np.ndarray, saturation: float | None = None) -> np.ndarray:
        """(..., H_cam, W_cam) camera frames -> (..., H, W) float32 canonical frames; pixels the camera does
        not cover take the frame's background level.  Where interpolating, a canonical pixel that draws on a
        camera pixel at `saturation` is set to `saturation`, so that it is still seen as saturated."""
        f = np.asarray(frames)
        flat = f.reshape(-1, *f.shape[-2:]).astype(np.float32)
        # Lanczos, not cubic: OpenCV's cubic kernel (a = -0.75) sharpens, which raised a near-perfect spot's Strehl
        # estimate by 2-3 % at 0.25 lambda F/D per pixel; Lanczos left it within 0.5 % (docs/decisions.md)
        interp = cv2.INTER_NEAREST if self.exact else cv2.INTER_LANCZOS4
        flags = interp | cv2.WARP_INVERSE_MAP
        out = np.empty((len(flat), *self.shape), np.float32)
        dsize = self.shape[::-1]
        for k, frame in enumerate(flat):
            fill = background_level(frame, BORDER_PX)
            out[k] = cv2.warpAffine(
                frame, self._map, dsize, flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=fill
            )
            if saturation is not None and not self.exact and frame.max() >= saturation:
                clipped = cv2.dilate((frame >= saturation).astype(np.uint8), np.ones((5, 5), np.uint8))
                near = cv2.warpAffine(clipped, self._map, dsize, flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP)
                out[k][near > 0] = saturation
        return out.reshape(*f.shape[:-2], *self.shape)
