"""Phase-diversity frames made with HCIPy, an optics package this project did not write.

Its own pupil (256 samples, anti-aliased edge), its own Noll Zernike basis and its own
Fraunhofer propagation; conventions checked against ours (optical axis on pixel
(H // 2, W // 2), Z_2 moves the spot to +x, images agree to 0.9999 in correlation).
With `integrate` > 1 each camera pixel integrates the intensity over its area (sampled
integrate x integrate times), which our model (point samples) does not do.

HCIPy is a benchmark-only dependency: `pip install hcipy`.
"""

from __future__ import annotations

import numpy as np


def _require():
    try:
        import hcipy
    except ImportError:
        raise SystemExit("this benchmark needs HCIPy: pip install hcipy") from None
    return hcipy


def intensities(
    coefficients: np.ndarray,
    diversity: tuple[float, ...],
    size: int = 128,
    pixel_scale: float = 0.25,
    integrate: int = 1,
) -> np.ndarray:
    """Focal intensities (S, K, size, size), arbitrary scale, by HCIPy."""
    hp = _require()
    c = np.atleast_2d(np.asarray(coefficients, float))
    pupil_grid = hp.make_pupil_grid(256, 1.0)
    aperture = hp.evaluate_supersampled(hp.make_circular_aperture(1.0), pupil_grid, 4)
    basis = hp.make_zernike_basis(c.shape[1], 1.0, pupil_grid, starting_mode=1)
    if integrate < 1 or integrate % 2 == 0:
        raise ValueError(f"integrate must be odd (sub-samples centred on each pixel), got {integrate}")
    q = int(round(integrate / pixel_scale))
    if abs(q * pixel_scale - integrate) > 1e-9:
        raise ValueError(f"pixel_scale {pixel_scale} x {integrate} sub-pixels must make whole samples per lambda/D")
    focal_grid = hp.make_focal_grid(q=q, num_airy=size * pixel_scale / 2, spatial_resolution=1.0)
    prop = hp.FraunhoferPropagator(pupil_grid, focal_grid)
    n = size * integrate
    out = np.empty((c.shape[0], len(diversity), size, size))
    for s, a in enumerate(c):
        wavefront = basis.linear_combination(a)
        for k, d in enumerate(diversity):
            field = aperture * np.exp(2j * np.pi * (wavefront + d * basis[3]))
            image = prop(hp.Wavefront(field, 1.0)).power.shaped
            if image.shape != (n, n):
                raise RuntimeError(f"HCIPy made a {image.shape} grid, expected {(n, n)}")
            # sub-samples centred on each pixel: the axis stays on pixel (size // 2, size // 2)
            image = np.roll(image, integrate // 2, axis=(0, 1))
            out[s, k] = image.reshape(size, integrate, size, integrate).mean(axis=(1, 3))
    return out
