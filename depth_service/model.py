"""The depth network: monodepth2's ResNet-18 encoder + depth decoder, its variants, and
the disparity -> metric depth conversion.

Variants (same block structure, see :data:`VARIANTS`):

- ``"resnet18"``: monodepth2 as published, width 1, input 640 x 192 (its KITTI size);
  loads monodepth2's weights.
- ``"small"`` (the shipped default): every layer at 1/4 of the channels, input
  128 x 96, the simulator camera's own resolution (``camera.width`` x
  ``camera.height``), so no detail is invented or thrown away by resizing.
  Measured on this project's 2-core CPU (torch 2.13, 1 thread,
  ``python bench/depth_model.py``): 0.90 M parameters vs 14.3 M; forward
  5 ms vs 181 ms for one frame, 25 ms vs 1.7 s for a batch of 8 (~35-70x the frames/s),
  which makes training on thousands of simulator frames and serving several actors
  practical on a CPU-only machine. Its fp32 checkpoint is 3.6 MB (the issue ships
  <= 10 MB); width 1/2 would be 14 MB and 2-3x slower: the choice to revisit if the
  trained small model misses depth-eval's targets.

Units: the network outputs a sigmoid disparity ``disp`` in (0, 1);
:func:`disp_to_depth` maps it to depth in [min_depth, max_depth] exactly as monodepth2;
``DepthNet.scale`` (fitted on simulator data, stored with the model) turns that into
metric z-depth in metres: ``z = scale * depth``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from depth_service.decoder import DepthDecoder
from depth_service.resnet import ResNetEncoder


@dataclass(frozen=True)
class Variant:
    """A network size: channel multiplier and input resolution (pixels)."""

    width_mult: float
    height: int
    width: int


VARIANTS: dict[str, Variant] = {
    "resnet18": Variant(width_mult=1.0, height=192, width=640),
    "small": Variant(width_mult=0.25, height=96, width=128),
}
DEFAULT_MIN_DEPTH_M, DEFAULT_MAX_DEPTH_M = 0.1, 100.0  # monodepth2's defaults


def disp_to_depth(disp: torch.Tensor, min_depth: float, max_depth: float
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """monodepth2's conversion of sigmoid output to (scaled disparity, depth).

    ``scaled_disp = 1 / max_depth + (1 / min_depth - 1 / max_depth) * disp`` and
    ``depth = 1 / scaled_disp``; works on tensors or arrays of any shape.
    """
    min_disp, max_disp = 1.0 / max_depth, 1.0 / min_depth
    scaled_disp = min_disp + (max_disp - min_disp) * disp
    return scaled_disp, 1.0 / scaled_disp


class DepthNet(nn.Module):
    """Encoder + decoder; ``forward(rgb)`` gives the scale-0 disparity.

    Attributes:
        variant: the :data:`VARIANTS` name it was built as ("custom" otherwise).
        height, width: input resolution the network was trained for (pixels).
        scale: metric factor, ``z_m = scale * disp_to_depth(disp)[1]``.
        min_depth, max_depth: the disp_to_depth limits the network was trained with.
    """

    def __init__(self, encoder: ResNetEncoder, decoder: DepthDecoder, *,
                 variant: str = "custom", height: int = 96, width: int = 128,
                 scale: float = 1.0, min_depth: float = DEFAULT_MIN_DEPTH_M,
                 max_depth: float = DEFAULT_MAX_DEPTH_M) -> None:
        super().__init__()
        if tuple(decoder.num_ch_enc) != tuple(encoder.num_ch_enc):
            raise ValueError(f"decoder expects encoder channels {decoder.num_ch_enc}, "
                             f"encoder has {encoder.num_ch_enc}")
        check_input_size(height, width)
        if not 0 < min_depth < max_depth:
            raise ValueError(f"need 0 < min_depth < max_depth, got {min_depth}, {max_depth}")
        self.encoder, self.decoder = encoder, decoder
        self.variant, self.height, self.width = variant, int(height), int(width)
        self.scale, self.min_depth, self.max_depth = float(scale), float(min_depth), float(max_depth)

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        """rgb float (B, 3, H, W) in [0, 1], H, W multiples of 32, >= 64 -> disp (B, 1, H, W)."""
        return self.forward_all_scales(rgb)[0]

    def forward_all_scales(self, rgb: torch.Tensor) -> list[torch.Tensor]:
        """Disparity at scales 0..3 (shape (B, 1, H / 2**s, W / 2**s)), for training."""
        if rgb.ndim != 4 or rgb.shape[1] != 3:
            raise ValueError(f"rgb must be (B, 3, H, W), got shape {tuple(rgb.shape)}")
        check_input_size(rgb.shape[2], rgb.shape[3])
        return self.decoder(self.encoder(rgb))

    def metric_depth(self, disp: torch.Tensor) -> torch.Tensor:
        """Metric z-depth in metres from sigmoid disparity (same shape)."""
        return self.scale * disp_to_depth(disp, self.min_depth, self.max_depth)[1]

    def describe(self) -> dict:
        """Plain-value summary (variant, input size, scale, depth limits, parameters)."""
        return {"variant": self.variant, "width_mult": self.encoder.width_mult,
                "height": self.height, "width": self.width, "scale": self.scale,
                "min_depth": self.min_depth, "max_depth": self.max_depth,
                "parameters": sum(p.numel() for p in self.parameters())}


def check_input_size(height: int, width: int) -> None:
    """The encoder downsamples 5 times: the input must be a multiple of 32 each way, and
    at least 64 so the stride-32 feature map is 2 pixels wide for reflection padding."""
    if height < 64 or width < 64 or height % 32 or width % 32:
        raise ValueError(f"input size must be multiples of 32 and >= 64, got {height}x{width} "
                         "(H x W)")


def build_depth_net(variant: str = "small", *, width_mult: float | None = None,
                    height: int | None = None, width: int | None = None,
                    **kwargs: float) -> DepthNet:
    """A fresh :class:`DepthNet` of a :data:`VARIANTS` entry; ``width_mult`` / ``height``
    / ``width`` override the variant's (the name becomes "custom" if any differs).
    ``kwargs`` go to DepthNet (scale, min_depth, max_depth)."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown depth variant {variant!r}; choose from {sorted(VARIANTS)}")
    base = VARIANTS[variant]
    chosen = Variant(base.width_mult if width_mult is None else float(width_mult),
                     base.height if height is None else int(height),
                     base.width if width is None else int(width))
    encoder = ResNetEncoder(chosen.width_mult)
    decoder = DepthDecoder(encoder.num_ch_enc, chosen.width_mult)
    return DepthNet(encoder, decoder, variant=variant if chosen == base else "custom",
                    height=chosen.height, width=chosen.width, **kwargs)


def rgb_to_input(rgb: np.ndarray | torch.Tensor, height: int, width: int,
                 device: torch.device | str = "cpu") -> torch.Tensor:
    """uint8 frames (B, H, W, 3) -> float network input (B, 3, height, width) in [0, 1].

    Resized with antialiased bilinear interpolation when the size differs (the same
    resampling in training and inference, so the network sees what it was trained on).
    """
    frames = torch.as_tensor(rgb)
    if frames.dtype != torch.uint8 or frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError("frames must be uint8 of shape (B, H, W, 3), got "
                         f"{frames.dtype} {tuple(frames.shape)}")
    x = frames.to(device).permute(0, 3, 1, 2).float().div_(255.0)
    if x.shape[2:] != (height, width):
        x = F.interpolate(x, size=(height, width), mode="bilinear", align_corners=False,
                          antialias=True)
    return x


def predict_depth(model: DepthNet, rgb: np.ndarray, *, metric: bool = True,
                  batch_size: int = 16, device: torch.device | str = "cpu") -> np.ndarray:
    """Depth at the frames' own resolution: uint8 (N, H, W, 3) -> float32 (N, H, W) m.

    The disparity is resized to (H, W) before it is inverted (monodepth2's evaluation);
    ``metric=False`` leaves out ``model.scale`` (the raw ``disp_to_depth`` depth).
    Runs in eval mode under ``torch.inference_mode``, ``batch_size`` frames at a time.
    """
    frames = np.asarray(rgb)
    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(f"rgb must be uint8 (N, H, W, 3), got {frames.dtype} {frames.shape}")
    _, h, w, _ = frames.shape
    factor = model.scale if metric else 1.0
    was_training = model.training
    model.eval()
    out = []
    with torch.inference_mode():
        for start in range(0, len(frames), batch_size):
            x = rgb_to_input(frames[start:start + batch_size], model.height, model.width, device)
            disp = resize_disparity(model(x), h, w)[:, 0]
            depth = disp_to_depth(disp, model.min_depth, model.max_depth)[1]
            out.append((factor * depth).float().cpu().numpy())
    model.train(was_training)
    return np.concatenate(out) if out else np.zeros((0, h, w), np.float32)


def resize_disparity(disp: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Bilinear resize of (B, 1, h, w) disparity to (B, 1, height, width); monodepth2
    resizes disparity (not depth) to the ground-truth size before inverting it."""
    if disp.shape[2:] == (height, width):
        return disp
    return F.interpolate(disp, size=(height, width), mode="bilinear", align_corners=False)
