"""The paper's U-Net: block structure, skip pattern, shapes and the pupil mask."""

import copy

import pytest
import torch
from torch import nn

from calibration.unet import DEPTH, TARGET_SCALE_WAVES, UNet, UNetSpec, pupil_mask


@pytest.fixture(scope="module")
def net():
    torch.manual_seed(0)
    return UNet(UNetSpec(base_channels=4, size=64)).eval()


def test_encoder_blocks_are_two_convolutions_and_a_pool(net):
    assert len(net.encoders) == DEPTH == 5
    for i, block in enumerate(net.encoders):
        convs = [m for m in block if isinstance(m, nn.Conv2d)]
        assert len(convs) == 2 and all(c.kernel_size == (3, 3) and c.padding == (1, 1) for c in convs)
        assert sum(isinstance(m, nn.ReLU) for m in block) == 2
        assert convs[1].out_channels == 4 * 2**i
    assert isinstance(net.pool, nn.MaxPool2d) and net.pool.kernel_size == 2
    assert net.bottleneck[0].out_channels == 4 * 2**DEPTH


def test_skips_only_from_the_three_deepest_encoders(net):
    """Decoders 1-3: transposed convolution, then a skip doubles the channels; 4-5: bilinear, no skip."""
    ch = UNetSpec(base_channels=4, size=64).channels()
    for i, (up, dec) in enumerate(zip(net.up, net.decoders, strict=True)):
        level = DEPTH - 1 - i
        if i < 3:
            assert isinstance(up, nn.ConvTranspose2d) and up.stride == (2, 2)
            assert dec[0].in_channels == 2 * ch[level]
        else:
            assert isinstance(up, nn.Upsample) and up.mode == "bilinear"
            assert dec[0].in_channels == ch[level + 1]
    # what reaches the decoders, by resolution: encoder outputs at 8, 4, 2 px (the deepest three) only
    seen = []
    hooks = [e.register_forward_hook(lambda m, i, o: seen.append(o.shape[-1])) for e in net.encoders]
    used = []
    orig = torch.cat

    def spy(tensors, dim=0):
        used.append(tensors[1].shape[-1])
        return orig(tensors, dim=dim)

    torch.cat = spy
    try:
        net(torch.rand(1, 2, 64, 64))
    finally:
        torch.cat = orig
        for h in hooks:
            h.remove()
    assert seen == [64, 32, 16, 8, 4] and used == [4, 8, 16]


def test_output_shape_linear_head_and_mask(net):
    x = torch.rand(3, 2, 64, 64)
    with torch.no_grad():
        y = net(x)
        w = net.wavefront_waves(x)
    assert y.shape == (3, 1, 64, 64) and w.shape == (3, 64, 64)
    mask = pupil_mask(64).bool()
    assert torch.all(y[:, 0, ~mask] == 0) and torch.all(y[:, 0, mask] != 0)
    assert torch.allclose(w, y[:, 0] * TARGET_SCALE_WAVES)
    assert isinstance(net.head, nn.Conv2d) and net.head.kernel_size == (1, 1)
    shifted = copy.deepcopy(net)
    with torch.no_grad():
        shifted.head.bias -= 1000.0
        assert (shifted(x)[:, 0, mask] < 0).all()  # a linear output, no activation after the head


def test_mask_is_the_inscribed_circle():
    m = pupil_mask(128)
    assert m[64, 0] == 1 and m[0, 0] == 0 and m[0, 64] == 1
    assert abs(float(m.mean()) - torch.pi / 4) < 0.01


def test_width_is_a_parameter_and_sizes_must_divide_by_32():
    small, paper = UNet(UNetSpec(base_channels=2, size=32)), UNetSpec()
    assert paper.base_channels == 64 and paper.size == 128
    assert sum(p.numel() for p in small.parameters()) < 200_000
    with pytest.raises(ValueError, match="multiple of 32"):
        UNet(UNetSpec(base_channels=2, size=48))
