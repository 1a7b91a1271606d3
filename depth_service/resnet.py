"""ResNet-18 encoder of the monodepth2 depth network, written here (torchvision is not
installed beside the pinned torch).

Parameter names follow torchvision's ``resnet18`` (``conv1``, ``bn1``,
``layer1.0.conv1`` ... ``layer4.1.bn2``, ``layerN.0.downsample.0/1``), and the encoder
sits under the attribute ``encoder`` of :class:`ResNetEncoder`, so the state dict of a
monodepth2 ``encoder.pth`` (keys ``encoder.conv1.weight`` ...) loads as-is. The
ImageNet classifier (``fc``) is left out: the depth network never uses it.

A ``width_mult`` below 1 narrows every layer by the same factor (the "small" variant);
the block structure, strides and key names stay the same.
"""

from __future__ import annotations

import torch
from torch import nn

# torchvision's resnet18: two BasicBlocks per stage; monodepth2's channels per feature map.
BLOCKS_PER_STAGE = (2, 2, 2, 2)
RESNET18_CHANNELS = (64, 64, 128, 256, 512)
IMAGE_MEAN, IMAGE_STD = 0.45, 0.225  # monodepth2's input normalisation


def scaled_channels(base: tuple[int, ...], width_mult: float) -> tuple[int, ...]:
    """``base`` channels times ``width_mult``, rounded, at least 1 each."""
    if not width_mult > 0:
        raise ValueError(f"width_mult must be > 0, got {width_mult}")
    return tuple(max(1, int(round(c * width_mult))) for c in base)


def _conv3x3(c_in: int, c_out: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(c_in, c_out, kernel_size=3, stride=stride, padding=1, bias=False)


class BasicBlock(nn.Module):
    """torchvision's ResNet BasicBlock: two 3x3 conv + BN, identity (or 1x1 projection)
    shortcut, ReLU after the sum."""

    def __init__(self, c_in: int, c_out: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = _conv3x3(c_in, c_out, stride)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = _conv3x3(c_out, c_out)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.downsample: nn.Module | None = None
        if stride != 1 or c_in != c_out:
            self.downsample = nn.Sequential(
                nn.Conv2d(c_in, c_out, kernel_size=1, stride=stride, bias=False),
                nn.BatchNorm2d(c_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet18(nn.Module):
    """The convolutional trunk of torchvision's resnet18 (no avgpool / fc)."""

    def __init__(self, width_mult: float = 1.0) -> None:
        super().__init__()
        stem, *stages = scaled_channels(RESNET18_CHANNELS, width_mult)
        self.conv1 = nn.Conv2d(3, stem, kernel_size=7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(stem)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        c_in = stem
        for index, (c_out, n_blocks) in enumerate(zip(stages, BLOCKS_PER_STAGE), start=1):
            stride = 1 if index == 1 else 2
            blocks = [BasicBlock(c_in, c_out, stride)]
            blocks += [BasicBlock(c_out, c_out) for _ in range(n_blocks - 1)]
            setattr(self, f"layer{index}", nn.Sequential(*blocks))
            c_in = c_out
        for m in self.modules():  # torchvision's initialisation
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)


class ResNetEncoder(nn.Module):
    """monodepth2's ``ResnetEncoder`` (18 layers, one input image).

    ``forward(x)`` takes RGB in [0, 1], shape (B, 3, H, W) with H and W multiples of 32,
    normalises it as ``(x - 0.45) / 0.225`` and returns 5 feature maps at strides
    2, 4, 8, 16, 32 with ``num_ch_enc`` channels (64, 64, 128, 256, 512 at width 1).
    """

    def __init__(self, width_mult: float = 1.0) -> None:
        super().__init__()
        self.width_mult = float(width_mult)
        self.num_ch_enc = scaled_channels(RESNET18_CHANNELS, width_mult)
        self.encoder = ResNet18(width_mult)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        e = self.encoder
        x = (x - IMAGE_MEAN) / IMAGE_STD
        f0 = e.relu(e.bn1(e.conv1(x)))
        f1 = e.layer1(e.maxpool(f0))
        f2 = e.layer2(f1)
        f3 = e.layer3(f2)
        return [f0, f1, f2, f3, e.layer4(f3)]
