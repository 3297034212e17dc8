"""The modified U-Net of Rodimkov et al. sec. 3.2: two field amplitudes in, a pupil wavefront map out.

Five encoder blocks (two 3x3 convolutions with padding 1 and ReLU, then 2x2 max pooling),
a bottleneck, five decoder blocks.  Only the three deepest encoder blocks feed skip
connections: the first three decoder blocks upsample by transposed convolution and
concatenate them; the last two upsample bilinearly with no skip.  A linear 1x1 output
convolution is multiplied by the circular pupil mask.

Input (B, 2, H, W): amplitudes at diversity -0.5 and 0 waves, each normalised by its
maximum.  Output (B, 1, H, W): the wavefront over the pupil (inscribed circle of the
H x W grid) divided by `TARGET_SCALE_WAVES`.  H and W must be multiples of 32.
"""

from __future__ import annotations

import torch
from pydantic import BaseModel, ConfigDict, Field
from torch import nn

from aoctl.core.optics.pupil import coordinates

TARGET_SCALE_WAVES = 3.0
DEPTH = 5
SKIPS = 3  # deepest encoder blocks that feed the decoder


class UNetSpec(BaseModel):
    """Architecture parameters; stored in the model card so a file rebuilds its network."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    base_channels: int = Field(64, ge=1, le=256, description="channels of the first encoder block, doubled per block")
    in_channels: int = Field(2, ge=1)
    size: int = Field(128, ge=32, le=2048, description="input and output side in pixels (multiple of 32)")

    def channels(self) -> list[int]:
        """Channels of encoder blocks 1..5 and of the bottleneck."""
        return [self.base_channels * 2**i for i in range(DEPTH + 1)]


def _double_conv(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, padding=1),
        nn.ReLU(inplace=True),
        nn.Conv2d(c_out, c_out, 3, padding=1),
        nn.ReLU(inplace=True),
    )


def pupil_mask(size: int) -> torch.Tensor:
    """Circular mask (size, size) of the pupil inscribed in the grid (the pupil module's coordinates)."""
    c = coordinates(size)
    return torch.as_tensor((c[None, :] ** 2 + c[:, None] ** 2) <= 1.0, dtype=torch.float32)


class UNet(nn.Module):
    """The paper's network; `forward` returns the masked, scaled map (B, 1, H, W)."""

    def __init__(self, spec: UNetSpec | None = None) -> None:
        super().__init__()
        self.spec = spec = spec or UNetSpec()
        if spec.size % 2**DEPTH:
            raise ValueError(f"U-Net input size must be a multiple of {2**DEPTH}, got {spec.size}")
        ch = spec.channels()
        self.encoders = nn.ModuleList(
            _double_conv(spec.in_channels if i == 0 else ch[i - 1], ch[i]) for i in range(DEPTH)
        )
        self.pool = nn.MaxPool2d(2)
        self.bottleneck = _double_conv(ch[DEPTH - 1], ch[DEPTH])
        self.up = nn.ModuleList()
        self.decoders = nn.ModuleList()
        c = ch[DEPTH]
        for level in range(DEPTH - 1, -1, -1):  # encoder level whose resolution each decoder restores
            out = ch[level]
            if DEPTH - 1 - level < SKIPS:
                self.up.append(nn.ConvTranspose2d(c, out, 2, stride=2))
                self.decoders.append(_double_conv(2 * out, out))
            else:
                self.up.append(nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False))
                self.decoders.append(_double_conv(c, out))
            c = out
        self.head = nn.Conv2d(c, 1, 1)
        self.register_buffer("mask", pupil_mask(spec.size)[None, None], persistent=False)

    def forward(self, amplitudes: torch.Tensor) -> torch.Tensor:
        x = amplitudes
        skips = []
        for encoder in self.encoders:
            x = encoder(x)
            skips.append(x)
            x = self.pool(x)
        x = self.bottleneck(x)
        for i, (up, decoder) in enumerate(zip(self.up, self.decoders, strict=True)):
            x = up(x)
            if i < SKIPS:
                x = torch.cat([x, skips[DEPTH - 1 - i]], dim=1)
            x = decoder(x)
        return self.head(x) * self.mask

    def wavefront_waves(self, amplitudes: torch.Tensor) -> torch.Tensor:
        """Predicted wavefront (B, H, W) in waves, zero outside the pupil."""
        return self(amplitudes)[:, 0] * TARGET_SCALE_WAVES
