"""Augmentations of Rodimkov et al. sec. 3.2.1 on field amplitudes, batched in torch.

Each of the four transforms is applied to each image (sample x plane) independently with
probability `p` (0.5 in the paper); one strength r in [0, 1] scales them all (the paper
draws r ~ U(0, 1) per batch):
- shift by U(-7r, 7r) pixels in x and y (bilinear, zero fill);
- 5 x 5 Gaussian blur with sigma ~ U(0.01r, 0.5r) pixels;
- quantisation float32 -> 8-bit float (e4m3) -> float32;
- additive uniform noise U(0, 0.07r) per pixel.
Images are renormalised by their maximum afterwards, as the network's inputs are.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

MAX_SHIFT_PX = 7.0
BLUR_SIGMA = (0.01, 0.5)
NOISE_MAX = 0.07


def _draw(shape: tuple[int, ...], generator: torch.Generator, device: torch.device) -> torch.Tensor:
    return torch.rand(shape, generator=generator, device=device)


def shift(images: torch.Tensor, dy: torch.Tensor, dx: torch.Tensor) -> torch.Tensor:
    """Shift (B, H, W) images by (dy, dx) pixels each (positive: towards larger index)."""
    b, h, w = images.shape
    theta = torch.zeros(b, 2, 3, dtype=images.dtype, device=images.device)
    theta[:, 0, 0] = theta[:, 1, 1] = 1.0
    theta[:, 0, 2] = -2.0 * dx / w  # normalised coordinates, align_corners=False
    theta[:, 1, 2] = -2.0 * dy / h
    grid = F.affine_grid(theta, (b, 1, h, w), align_corners=False)
    return F.grid_sample(images[:, None], grid, mode="bilinear", padding_mode="zeros", align_corners=False)[:, 0]


def gaussian_blur(images: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """5 x 5 Gaussian blur of (B, H, W) images, one sigma (pixels) each, zero padding."""
    b = images.shape[0]
    r = torch.arange(-2, 3, dtype=images.dtype, device=images.device)
    g = torch.exp(-0.5 * (r[None] / sigma[:, None].clamp_min(1e-6)) ** 2)
    g = g / g.sum(dim=1, keepdim=True)
    kernels = (g[:, :, None] * g[:, None, :])[:, None]  # (B, 1, 5, 5)
    return F.conv2d(images[None], kernels, padding=2, groups=b)[0]


def quantise_fp8(images: torch.Tensor) -> torch.Tensor:
    """Round through 8-bit floating point (e4m3) and back."""
    return images.to(torch.float8_e4m3fn).to(images.dtype)


def augment(amplitudes: torch.Tensor, strength: float, generator: torch.Generator, p: float = 0.5) -> torch.Tensor:
    """Augmented copy of amplitudes (S, K, H, W) at strength r = `strength`."""
    if not 0.0 <= strength <= 1.0:
        raise ValueError(f"augmentation strength must lie in [0, 1], got {strength}")
    s, k, h, w = amplitudes.shape
    x = amplitudes.reshape(s * k, h, w).clone()
    n, dev, r = s * k, amplitudes.device, float(strength)

    def chosen() -> torch.Tensor:
        return _draw((n,), generator, dev) < p

    m = chosen()
    if m.any():
        d = (2 * _draw((2, n), generator, dev) - 1) * MAX_SHIFT_PX * r
        x[m] = shift(x[m], d[0][m].to(x.dtype), d[1][m].to(x.dtype))
    m = chosen()
    if m.any():
        lo, hi = BLUR_SIGMA
        sigma = (lo + (hi - lo) * _draw((n,), generator, dev)) * r
        x[m] = gaussian_blur(x[m], sigma[m].to(x.dtype))
    m = chosen()
    if m.any():
        x[m] = quantise_fp8(x[m])
    m = chosen()
    if m.any():
        x[m] = x[m] + _draw((int(m.sum()), h, w), generator, dev).to(x.dtype) * NOISE_MAX * r
    peak = x.flatten(1).max(dim=1).values.clamp_min(torch.finfo(x.dtype).tiny)
    return (x / peak[:, None, None]).view(s, k, h, w)
