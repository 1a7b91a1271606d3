"""monodepth2's depth decoder (Godard et al. 2019, ``networks/depth_decoder.py``).

Five up-sampling stages i = 4..0, each: ConvBlock (reflection-padded 3x3 conv + ELU),
nearest x2 up-sampling, concatenation with encoder feature ``i - 1`` (skip connection,
none at i = 0), a second ConvBlock. Disparity heads (reflection-padded 3x3 conv +
sigmoid) at scales 0..3; scale s has 1 / 2**s of the input resolution.

Parameter names match monodepth2's ``depth.pth``: the blocks live in one
``nn.ModuleList`` called ``decoder`` in monodepth2's insertion order
(upconv (4, 0), (4, 1), (3, 0), ..., (0, 1), then dispconv 0, 1, 2, 3), so keys read
``decoder.0.conv.conv.weight`` ... ``decoder.13.conv.weight``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from depth_service.resnet import scaled_channels

DECODER_CHANNELS = (16, 32, 64, 128, 256)  # monodepth2's num_ch_dec
SCALES = (0, 1, 2, 3)


class Conv3x3(nn.Module):
    """Reflection padding by 1 then a 3x3 convolution (keeps H, W)."""

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__()
        self.pad = nn.ReflectionPad2d(1)
        self.conv = nn.Conv2d(c_in, c_out, kernel_size=3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(self.pad(x))


class ConvBlock(nn.Module):
    """:class:`Conv3x3` followed by ELU."""

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__()
        self.conv = Conv3x3(c_in, c_out)
        self.nonlin = nn.ELU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.nonlin(self.conv(x))


class DepthDecoder(nn.Module):
    """Decoder from the 5 encoder features (channels ``num_ch_enc``) to sigmoid disparity.

    ``forward(features)`` returns a list of 4 disparity maps in (0, 1), index s = scale s,
    shape (B, 1, H / 2**s, W / 2**s) for an encoder input of (B, 3, H, W).
    """

    def __init__(self, num_ch_enc: tuple[int, ...], width_mult: float = 1.0) -> None:
        super().__init__()
        if len(num_ch_enc) != 5:
            raise ValueError(f"need 5 encoder channel counts, got {num_ch_enc}")
        self.num_ch_enc = tuple(int(c) for c in num_ch_enc)
        self.num_ch_dec = scaled_channels(DECODER_CHANNELS, width_mult)
        enc, dec = self.num_ch_enc, self.num_ch_dec
        blocks: list[nn.Module] = []
        for i in range(4, -1, -1):
            blocks.append(ConvBlock(enc[-1] if i == 4 else dec[i + 1], dec[i]))  # upconv i 0
            blocks.append(ConvBlock(dec[i] + (enc[i - 1] if i > 0 else 0), dec[i]))  # i 1
        blocks += [Conv3x3(dec[s], 1) for s in SCALES]  # dispconv s
        self.decoder = nn.ModuleList(blocks)
        self.sigmoid = nn.Sigmoid()

    def upconv(self, i: int, j: int) -> nn.Module:
        """monodepth2's ``convs[("upconv", i, j)]``."""
        return self.decoder[2 * (4 - i) + j]

    def dispconv(self, s: int) -> nn.Module:
        """monodepth2's ``convs[("dispconv", s)]``."""
        return self.decoder[10 + s]

    def forward(self, features: list[torch.Tensor]) -> list[torch.Tensor]:
        x = features[-1]
        disps: dict[int, torch.Tensor] = {}
        for i in range(4, -1, -1):
            x = F.interpolate(self.upconv(i, 0)(x), scale_factor=2, mode="nearest")
            if i > 0:
                x = torch.cat([x, features[i - 1]], dim=1)
            x = self.upconv(i, 1)(x)
            if i in SCALES:
                disps[i] = self.sigmoid(self.dispconv(i)(x))
        return [disps[s] for s in SCALES]
