"""Depth network weights on disk: monodepth2's folder layout and zenav's own checkpoint.

monodepth2 layout (what its ``trainer.save_model`` writes and its ``test_simple.py`` /
``evaluate_depth.py`` read), one folder:

- ``encoder.pth``: the ``ResnetEncoder`` state dict (``encoder.conv1.weight``, ...,
  ``encoder.layer4.1.bn2.num_batches_tracked``, ``encoder.fc.weight``,
  ``encoder.fc.bias``) plus the non-tensor entries ``height``, ``width`` (the input
  size it was trained at) and ``use_stereo``;
- ``depth.pth``: the ``DepthDecoder`` state dict (``decoder.0.conv.conv.weight`` ...).

Loading ignores unknown non-tensor entries and the ImageNet classifier ``encoder.fc.*``
(the depth network has none); any missing, unexpected or wrongly shaped tensor is an
error that names it. The width multiplier is read off the tensor shapes, so a "small"
model saved in this layout loads back too. monodepth2 weights are defined up to scale:
mono models get ``scale = 1``; stereo-trained ones (``use_stereo``) get monodepth2's
``STEREO_SCALE_FACTOR`` 5.4 (KITTI baseline 0.54 m over its nominal 0.1).
``save_monodepth2`` writes zero ``fc`` tensors of torchvision's shape so monodepth2's own
strict loaders accept the folder, plus zenav's ``scale`` / ``min_depth`` / ``max_depth``
as extra non-tensor entries (monodepth2 filters such entries out).

zenav checkpoint: one ``torch.save`` file of plain values and tensors (loadable with
``weights_only=True``): format tag, variant, input size, width multiplier, scale,
min / max depth, the DepthNet state dict and a caller's ``meta`` dict.

Shipped default: :data:`SHIPPED_WEIGHTS` (``depth_service/weights/small.pt``, the
"small" variant trained by ``zenav depth-train``; its README records how);
:func:`load_configured_model` picks it when ``depth.weights`` is empty.
"""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path
from typing import Any, Mapping

import torch

from depth_service.decoder import DECODER_CHANNELS
from depth_service.model import DepthNet, VARIANTS, build_depth_net
from depth_service.resnet import RESNET18_CHANNELS
from deploy.runtime.config import DepthSection

ENCODER_FILE, DECODER_FILE = "encoder.pth", "depth.pth"
STEREO_SCALE_FACTOR = 5.4  # monodepth2's evaluate_depth.py
IMAGENET_CLASSES = 1000
CHECKPOINT_FORMAT, CHECKPOINT_VERSION = "zenav-depth", 1
SHIPPED_WEIGHTS = Path(__file__).resolve().parent / "weights" / "small.pt"


class WeightsError(ValueError):
    """A weights file or folder does not fit the depth network; the message says why."""


def _variant_name(width_mult: float, height: int, width: int) -> str:
    for name, v in VARIANTS.items():
        if (v.width_mult, v.height, v.width) == (width_mult, height, width):
            return name
    return "custom"


def _build(width_mult: float, height: int, width: int, **kwargs: float) -> DepthNet:
    model = build_depth_net("resnet18", width_mult=width_mult, height=height, width=width,
                            **kwargs)
    model.variant = _variant_name(width_mult, height, width)
    return model


def _short(names: list[str], limit: int = 8) -> str:
    more = f" (+{len(names) - limit} more)" if len(names) > limit else ""
    return ", ".join(names[:limit]) + more


def check_state_dict(module: torch.nn.Module, tensors: Mapping[str, torch.Tensor],
                     source: str, ignore_prefixes: tuple[str, ...] = ()) -> None:
    """Raise :class:`WeightsError` naming every missing, unexpected or mis-shaped tensor.

    ``num_batches_tracked`` may be absent (pre-0.4.1 PyTorch files; torch fills it in).
    """
    expected = module.state_dict()
    given = {k: v for k, v in tensors.items() if not k.startswith(ignore_prefixes)}
    missing = [k for k in expected if k not in given and not k.endswith("num_batches_tracked")]
    unexpected = [k for k in given if k not in expected]
    shapes = [f"{k} {tuple(given[k].shape)} != {tuple(v.shape)}" for k, v in expected.items()
              if k in given and tuple(given[k].shape) != tuple(v.shape)]
    problems = []
    if missing:
        problems.append(f"missing tensors: {_short(missing)}")
    if unexpected:
        problems.append(f"unexpected tensors: {_short(unexpected)}")
    if shapes:
        problems.append(f"shape mismatches (file != model): {_short(shapes)}")
    if problems:
        raise WeightsError(f"{source}: " + "; ".join(problems))


def _torch_load(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise WeightsError(f"{path}: no such file")
    data = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(data, Mapping):
        raise WeightsError(f"{path}: expected a dict, got {type(data).__name__}")
    return dict(data)


def _width_mult(tensors: Mapping[str, torch.Tensor], key: str, base: int, source: str) -> float:
    if key not in tensors:
        raise WeightsError(f"{source}: missing tensors: {key}")
    return tensors[key].shape[0] / base


def load_monodepth2(folder: str | Path) -> DepthNet:
    """Load a monodepth2 weights folder (``encoder.pth`` + ``depth.pth``) as a DepthNet.

    The model's input size is the file's ``height`` / ``width``; its width multiplier is
    read off ``encoder.conv1.weight``. Returns the model in eval mode on the CPU.
    """
    folder = Path(folder)
    enc_path, dec_path = folder / ENCODER_FILE, folder / DECODER_FILE
    enc = _torch_load(enc_path)
    dec = _torch_load(dec_path)
    for key in ("height", "width"):
        if not isinstance(enc.get(key), int):
            raise WeightsError(f"{enc_path}: needs an integer {key!r} entry "
                               f"(the input size), got {enc.get(key)!r}")
    enc_tensors = {k: v for k, v in enc.items() if isinstance(v, torch.Tensor)}
    dec_tensors = {k: v for k, v in dec.items() if isinstance(v, torch.Tensor)}
    enc_mult = _width_mult(enc_tensors, "encoder.conv1.weight", RESNET18_CHANNELS[0],
                           str(enc_path))
    dec_mult = _width_mult(dec_tensors, "decoder.0.conv.conv.weight", DECODER_CHANNELS[-1],
                           str(dec_path))
    if enc_mult != dec_mult:
        raise WeightsError(f"{folder}: encoder width x{enc_mult:g} and decoder width "
                           f"x{dec_mult:g} differ")
    scale = float(enc.get("scale", STEREO_SCALE_FACTOR if enc.get("use_stereo") else 1.0))
    limits = {k: float(enc[k]) for k in ("min_depth", "max_depth") if k in enc}
    try:
        model = _build(enc_mult, enc["height"], enc["width"], scale=scale, **limits)
    except ValueError as exc:
        raise WeightsError(f"{enc_path}: {exc}") from exc
    check_state_dict(model.encoder, enc_tensors, str(enc_path), ignore_prefixes=("encoder.fc.",))
    check_state_dict(model.decoder, dec_tensors, str(dec_path))
    model.encoder.load_state_dict(
        {k: v for k, v in enc_tensors.items() if not k.startswith("encoder.fc.")}, strict=False)
    model.decoder.load_state_dict(dec_tensors)
    return model.eval()


def save_monodepth2(model: DepthNet, folder: str | Path) -> None:
    """Write ``model`` as monodepth2's ``encoder.pth`` + ``depth.pth`` into ``folder``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    enc: OrderedDict[str, Any] = OrderedDict(
        (k, v.detach().cpu().clone()) for k, v in model.encoder.state_dict().items())
    c4 = model.encoder.num_ch_enc[-1]
    enc["encoder.fc.weight"] = torch.zeros(IMAGENET_CLASSES, c4)
    enc["encoder.fc.bias"] = torch.zeros(IMAGENET_CLASSES)
    enc.update(height=model.height, width=model.width, use_stereo=False, scale=model.scale,
               min_depth=model.min_depth, max_depth=model.max_depth)
    dec = OrderedDict((k, v.detach().cpu().clone()) for k, v in model.decoder.state_dict().items())
    torch.save(enc, folder / ENCODER_FILE)
    torch.save(dec, folder / DECODER_FILE)


def save_depth_checkpoint(path: str | Path, model: DepthNet,
                          meta: Mapping[str, Any] | None = None) -> None:
    """Write zenav's depth checkpoint. ``meta`` (e.g. the training report) must hold
    only plain values (str, int, float, bool, None, lists / dicts of them)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({
        "format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION,
        "variant": model.variant, "width_mult": model.encoder.width_mult,
        "height": model.height, "width": model.width, "scale": model.scale,
        "min_depth": model.min_depth, "max_depth": model.max_depth,
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "meta": dict(meta or {}),
    }, path)


def load_depth_checkpoint(path: str | Path) -> tuple[DepthNet, dict[str, Any]]:
    """Read a checkpoint of :func:`save_depth_checkpoint` -> (model in eval mode, meta)."""
    path = Path(path)
    data = _torch_load(path)
    if data.get("format") != CHECKPOINT_FORMAT:
        raise WeightsError(f"{path}: not a zenav depth checkpoint (format "
                           f"{data.get('format')!r}, expected {CHECKPOINT_FORMAT!r})")
    if data.get("version") != CHECKPOINT_VERSION:
        raise WeightsError(f"{path}: checkpoint version {data.get('version')!r}, "
                           f"this zenav reads {CHECKPOINT_VERSION}")
    model = _build(float(data["width_mult"]), int(data["height"]), int(data["width"]),
                   scale=float(data["scale"]), min_depth=float(data["min_depth"]),
                   max_depth=float(data["max_depth"]))
    model.variant = str(data["variant"])
    check_state_dict(model, data["state_dict"], str(path))
    model.load_state_dict(data["state_dict"])
    return model.eval(), dict(data.get("meta", {}))


def load_depth_weights(path: str | Path) -> DepthNet:
    """``depth.weights`` of the config: a monodepth2 folder or a zenav checkpoint file."""
    path = Path(path)
    if path.is_dir():
        return load_monodepth2(path)
    return load_depth_checkpoint(path)[0]


def load_configured_model(depth: DepthSection) -> DepthNet:
    """The network of a run's ``[depth]`` section, in eval mode on the CPU.

    ``depth.weights`` (a monodepth2 folder or a zenav checkpoint, see
    :func:`load_depth_weights`) when set; otherwise the shipped checkpoint
    :data:`SHIPPED_WEIGHTS`, which is the "small" variant, so ``depth.model`` must be
    "small" then (random weights would give meaningless ranges).
    """
    if depth.weights:
        return load_depth_weights(depth.weights)
    if depth.model != "small":
        raise WeightsError(f"depth.model={depth.model!r} has no shipped weights; set "
                           "depth.weights to a monodepth2 folder or a zenav checkpoint")
    if not SHIPPED_WEIGHTS.is_file():
        raise WeightsError(f"{SHIPPED_WEIGHTS}: the shipped depth checkpoint is missing; "
                           "train one with `zenav depth-train` or set depth.weights")
    return load_depth_checkpoint(SHIPPED_WEIGHTS)[0]
