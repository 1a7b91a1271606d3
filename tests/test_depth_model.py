"""Depth network: architecture, monodepth2 / zenav weights files, losses, metrics,
training. Small inputs throughout so the file runs in seconds on 2 cores."""

from __future__ import annotations

import math
from collections import OrderedDict

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from depth_service import (VARIANTS, WeightsError, build_depth_net, disp_to_depth,
                           load_depth_checkpoint, load_depth_weights, load_monodepth2,
                           save_depth_checkpoint, save_monodepth2)
from depth_service.losses import (depth_metrics, range_metrics, supervised_depth_loss,
                                  valid_depth_mask)
from depth_service.train import colour_jitter, random_flip, train_depth

torch.set_num_threads(2)

BN_ENTRIES = ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")


def _bn(prefix: str, c: int) -> list[tuple[str, tuple[int, ...]]]:
    return [(f"{prefix}.{e}", () if e == "num_batches_tracked" else (c,)) for e in BN_ENTRIES]


def torchvision_resnet18_entries() -> list[tuple[str, tuple[int, ...]]]:
    """torchvision resnet18's state-dict (name, shape) in order, without ``fc``."""
    out = [("conv1.weight", (64, 3, 7, 7))] + _bn("bn1", 64)
    c_in = 64
    for layer, c in enumerate((64, 128, 256, 512), start=1):
        for block in range(2):
            p, cin = f"layer{layer}.{block}", c_in if block == 0 else c
            out += [(f"{p}.conv1.weight", (c, cin, 3, 3))] + _bn(f"{p}.bn1", c)
            out += [(f"{p}.conv2.weight", (c, c, 3, 3))] + _bn(f"{p}.bn2", c)
            if block == 0 and layer > 1:
                out += [(f"{p}.downsample.0.weight", (c, cin, 1, 1))] + _bn(f"{p}.downsample.1", c)
        c_in = c
    return out


# monodepth2 DepthDecoder(num_ch_enc=[64, 64, 128, 256, 512]): (out, in) channels of
# upconv (4,0), (4,1), (3,0), ..., (0,1), then dispconv 0..3, in ModuleList order.
MONODEPTH2_DECODER = [(256, 512), (256, 512), (128, 256), (128, 256), (64, 128), (64, 128),
                      (32, 64), (32, 96), (16, 32), (16, 16), (1, 16), (1, 32), (1, 64), (1, 128)]


def monodepth2_decoder_entries() -> list[tuple[str, tuple[int, ...]]]:
    out = []
    for i, (c_out, c_in) in enumerate(MONODEPTH2_DECODER):
        conv = f"decoder.{i}.conv.conv" if i < 10 else f"decoder.{i}.conv"
        out += [(f"{conv}.weight", (c_out, c_in, 3, 3)), (f"{conv}.bias", (c_out,))]
    return out


def _random_tensor(name: str, shape: tuple[int, ...], gen: torch.Generator) -> torch.Tensor:
    if name.endswith("num_batches_tracked"):
        return torch.tensor(1000, dtype=torch.long)
    if name.endswith("running_var"):
        return torch.rand(shape, generator=gen) + 0.5
    return torch.randn(shape, generator=gen) * 0.05


def write_monodepth2_folder(folder, height: int = 64, width: int = 64, seed: int = 0,
                            **extra) -> tuple[OrderedDict, OrderedDict]:
    """A checkpoint pair in monodepth2's exact layout, written with plain torch.save."""
    gen = torch.Generator().manual_seed(seed)
    enc = OrderedDict((f"encoder.{k}", _random_tensor(k, s, gen))
                      for k, s in torchvision_resnet18_entries())
    enc["encoder.fc.weight"] = torch.randn(1000, 512, generator=gen)
    enc["encoder.fc.bias"] = torch.randn(1000, generator=gen)
    enc.update(height=height, width=width, use_stereo=False, **extra)
    dec = OrderedDict((k, _random_tensor(k, s, gen)) for k, s in monodepth2_decoder_entries())
    folder.mkdir(parents=True, exist_ok=True)
    torch.save(enc, folder / "encoder.pth")
    torch.save(dec, folder / "depth.pth")
    return enc, dec


# --- architecture ----------------------------------------------------------------------

@pytest.mark.parametrize("variant", ["resnet18", "small"])
def test_feature_and_disparity_shapes(variant: str) -> None:
    model = build_depth_net(variant, height=64, width=96).eval()
    x = torch.rand(2, 3, 64, 96)
    feats = model.encoder(x)
    channels = [64, 64, 128, 256, 512] if variant == "resnet18" else [16, 16, 32, 64, 128]
    assert [tuple(f.shape) for f in feats] == [
        (2, c, 64 // 2 ** (k + 1), 96 // 2 ** (k + 1)) for k, c in enumerate(channels)]
    disps = model.decoder(feats)
    assert [tuple(d.shape) for d in disps] == [(2, 1, 64 // 2 ** s, 96 // 2 ** s) for s in range(4)]
    assert all(((d > 0) & (d < 1)).all() for d in disps)
    assert torch.equal(model(x), disps[0])


def test_encoder_keys_are_torchvision_resnet18() -> None:
    state = build_depth_net("resnet18").encoder.state_dict()
    expected = [(f"encoder.{k}", s) for k, s in torchvision_resnet18_entries()]
    assert [(k, tuple(v.shape)) for k, v in state.items()] == expected
    # torchvision's resnet18 has 122 entries; the depth encoder drops fc.weight / fc.bias
    assert len(state) == 122 - 2
    assert list(state)[0] == "encoder.conv1.weight"
    assert list(state)[-1] == "encoder.layer4.1.bn2.num_batches_tracked"


def test_decoder_keys_are_monodepth2_depth_pth() -> None:
    state = build_depth_net("resnet18").decoder.state_dict()
    assert [(k, tuple(v.shape)) for k, v in state.items()] == monodepth2_decoder_entries()
    assert list(state)[0] == "decoder.0.conv.conv.weight"
    assert list(state)[-1] == "decoder.13.conv.bias"


def test_parameter_counts() -> None:
    full = build_depth_net("resnet18").describe()["parameters"]
    small = build_depth_net("small").describe()["parameters"]
    assert full == 14_329_236  # 11.18 M ResNet-18 trunk + 3.15 M monodepth2 decoder
    assert small < full / 10
    assert VARIANTS["resnet18"].height == 192 and VARIANTS["resnet18"].width == 640


def test_encoder_normalises_input() -> None:
    model = build_depth_net("small", height=64, width=64).eval()
    x = torch.rand(1, 3, 64, 64)
    e = model.encoder.encoder
    bn = e.bn1
    manual = F.relu(F.batch_norm(F.conv2d((x - 0.45) / 0.225, e.conv1.weight, stride=2,
                                          padding=3), bn.running_mean, bn.running_var,
                                 bn.weight, bn.bias, eps=bn.eps))
    torch.testing.assert_close(model.encoder(x)[0], manual)


def test_bad_input_sizes_are_rejected() -> None:
    model = build_depth_net("small")
    with pytest.raises(ValueError, match="multiples of 32"):
        model(torch.rand(1, 3, 50, 64))
    with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
        model(torch.rand(3, 64, 64))
    with pytest.raises(ValueError, match="unknown depth variant"):
        build_depth_net("resnet50")


def test_disp_to_depth_formula() -> None:
    disp = torch.tensor([0.0, 0.5, 1.0])
    scaled, depth = disp_to_depth(disp, 0.1, 100.0)
    torch.testing.assert_close(scaled, torch.tensor([0.01, 0.01 + 9.99 * 0.5, 10.0]))
    torch.testing.assert_close(depth, torch.tensor([100.0, 1 / 5.005, 0.1]))
    model = build_depth_net("small", scale=2.5)
    torch.testing.assert_close(model.metric_depth(disp), 2.5 * depth)


# --- monodepth2 layout --------------------------------------------------------------------

def test_load_monodepth2_layout(tmp_path) -> None:
    enc, dec = write_monodepth2_folder(tmp_path / "mono_64x64", some_option="ignored")
    model = load_monodepth2(tmp_path / "mono_64x64")
    assert (model.variant, model.height, model.width, model.scale) == ("custom", 64, 64, 1.0)
    loaded = {**model.encoder.state_dict(), **model.decoder.state_dict()}
    for key, value in [*enc.items(), *dec.items()]:
        if isinstance(value, torch.Tensor) and not key.startswith("encoder.fc."):
            assert torch.equal(loaded[key], value), key
    # the first block against the file's tensors, computed by hand
    x = torch.rand(1, 3, 64, 64)
    f0 = F.relu(F.batch_norm(F.conv2d((x - 0.45) / 0.225, enc["encoder.conv1.weight"],
                                      stride=2, padding=3),
                             enc["encoder.bn1.running_mean"], enc["encoder.bn1.running_var"],
                             enc["encoder.bn1.weight"], enc["encoder.bn1.bias"]))
    with torch.inference_mode():
        torch.testing.assert_close(model.encoder(x)[0], f0)
        disp = model(x)
    assert disp.shape == (1, 1, 64, 64)

    # saved back in the same layout: identical keys (plus zenav's scale entries), same output
    save_monodepth2(model, tmp_path / "again")
    enc2 = torch.load(tmp_path / "again" / "encoder.pth", weights_only=True)
    dec2 = torch.load(tmp_path / "again" / "depth.pth", weights_only=True)
    assert list(dec2) == list(dec)
    assert [k for k in enc2 if isinstance(enc2[k], torch.Tensor)] == [
        k for k in enc if isinstance(enc[k], torch.Tensor)]
    assert (enc2["height"], enc2["width"], enc2["use_stereo"]) == (64, 64, False)
    again = load_monodepth2(tmp_path / "again")
    with torch.inference_mode():
        torch.testing.assert_close(again(x), disp, rtol=0, atol=0)


def test_monodepth2_stereo_models_get_stereo_scale(tmp_path) -> None:
    folder = tmp_path / "stereo"
    write_monodepth2_folder(folder)
    enc = torch.load(folder / "encoder.pth", weights_only=True)
    enc["use_stereo"] = True
    torch.save(enc, folder / "encoder.pth")
    assert load_monodepth2(folder).scale == pytest.approx(5.4)


def test_small_variant_round_trips_through_monodepth2_layout(tmp_path) -> None:
    model = build_depth_net("small", scale=1.7, min_depth=0.05, max_depth=20.0).eval()
    save_monodepth2(model, tmp_path / "small")
    back = load_monodepth2(tmp_path / "small")
    assert back.describe() == model.describe()
    x = torch.rand(2, 3, 96, 128)
    with torch.inference_mode():
        torch.testing.assert_close(back(x), model(x), rtol=0, atol=0)


def _break(folder, file: str, edit) -> None:
    data = torch.load(folder / file, weights_only=True)
    edit(data)
    torch.save(data, folder / file)


@pytest.mark.parametrize("file, edit, message", [
    ("encoder.pth", lambda d: d.pop("encoder.layer3.1.bn2.weight"),
     r"encoder\.pth: missing tensors: encoder\.layer3\.1\.bn2\.weight"),
    ("depth.pth", lambda d: d.pop("decoder.13.conv.bias"),
     r"depth\.pth: missing tensors: decoder\.13\.conv\.bias"),
    ("depth.pth", lambda d: d.__setitem__("decoder.7.conv.conv.weight", torch.zeros(32, 95, 3, 3)),
     r"shape mismatches.*decoder\.7\.conv\.conv\.weight \(32, 95, 3, 3\) != \(32, 96, 3, 3\)"),
    ("encoder.pth", lambda d: d.__setitem__("encoder.layer5.0.conv1.weight", torch.zeros(1)),
     r"unexpected tensors: encoder\.layer5\.0\.conv1\.weight"),
    ("encoder.pth", lambda d: d.pop("height"), r"needs an integer 'height'"),
])
def test_bad_monodepth2_files_name_the_problem(tmp_path, file, edit, message) -> None:
    write_monodepth2_folder(tmp_path)
    _break(tmp_path, file, edit)
    with pytest.raises(WeightsError, match=message):
        load_monodepth2(tmp_path)


def test_missing_monodepth2_file(tmp_path) -> None:
    with pytest.raises(WeightsError, match=r"encoder\.pth: no such file"):
        load_monodepth2(tmp_path)


# --- zenav checkpoint ----------------------------------------------------------------------

def test_zenav_checkpoint_round_trip(tmp_path) -> None:
    model = build_depth_net("small", scale=0.8, max_depth=10.0).eval()
    path = tmp_path / "depth_small.pt"
    save_depth_checkpoint(path, model, {"command": "zenav depth-train", "steps": 3})
    raw = torch.load(path, weights_only=True)
    assert (raw["variant"], raw["height"], raw["width"], raw["scale"]) == ("small", 96, 128, 0.8)
    back, meta = load_depth_checkpoint(path)
    assert meta == {"command": "zenav depth-train", "steps": 3}
    assert back.describe() == model.describe()
    x = torch.rand(1, 3, 96, 128)
    with torch.inference_mode():
        torch.testing.assert_close(back(x), model(x), rtol=0, atol=0)
    assert load_depth_weights(path).scale == 0.8
    save_monodepth2(model, tmp_path / "folder")
    assert load_depth_weights(tmp_path / "folder").variant == "small"


def test_foreign_checkpoint_is_rejected(tmp_path) -> None:
    torch.save({"state_dict": {}}, tmp_path / "other.pt")
    with pytest.raises(WeightsError, match="not a zenav depth checkpoint"):
        load_depth_checkpoint(tmp_path / "other.pt")


# --- losses and metrics --------------------------------------------------------------------

def _scene(shape=(2, 1, 8, 12)) -> torch.Tensor:
    return torch.rand(shape, generator=torch.Generator().manual_seed(1)) * 3.0 + 0.2


def test_loss_is_zero_for_a_perfect_prediction() -> None:
    gt = _scene()
    loss, parts = supervised_depth_loss(gt.clone(), gt, valid_depth_mask(gt, 0.1, 10.0))
    assert float(loss) == pytest.approx(0.0, abs=1e-6)
    assert parts == pytest.approx({"si": 0.0, "l1_inv": 0.0}, abs=1e-6)


def test_loss_terms_against_their_formulas() -> None:
    gt = _scene()
    pred = 2.0 * gt
    _, parts = supervised_depth_loss(pred, gt, torch.ones_like(gt, dtype=torch.bool))
    # a global factor 2: g = log 2 everywhere, si = log(2)^2 * (1 - 0.5)
    assert parts["si"] == pytest.approx(0.5 * math.log(2) ** 2, rel=1e-5)
    assert parts["l1_inv"] == pytest.approx(float((0.5 / gt).mean()), rel=1e-5)


def test_loss_ignores_invalid_pixels_and_keeps_gradients() -> None:
    gt = _scene()
    gt[0, 0, 0, :] = float("inf")  # sky / beyond the far plane
    gt[1, 0, 1, :] = 0.0           # no return
    mask = valid_depth_mask(gt, 0.1, 10.0)
    assert int((~mask).sum()) == 24
    pred = torch.where(mask, gt, torch.full_like(gt, 5.0)).requires_grad_(True)
    loss, _ = supervised_depth_loss(pred, gt, mask)
    loss.backward()
    assert float(loss.detach()) == pytest.approx(0.0, abs=1e-6)
    empty, _ = supervised_depth_loss(pred, gt, torch.zeros_like(mask))
    empty.backward()
    assert float(empty.detach()) == 0.0


def test_depth_metrics_perfect_and_known_errors() -> None:
    gt = _scene()[:, 0].numpy()
    perfect = depth_metrics(gt, gt, 0.1, 10.0)
    assert perfect["abs_rel"] == pytest.approx(0.0, abs=1e-12)
    assert perfect["rmse"] == pytest.approx(0.0, abs=1e-12)
    assert (perfect["a1"], perfect["a2"], perfect["a3"], perfect["n_images"]) == (1.0, 1.0, 1.0, 2)
    doubled = depth_metrics(2 * gt, gt, 0.1, 100.0)
    assert doubled["abs_rel"] == pytest.approx(1.0)
    assert doubled["rmse_log"] == pytest.approx(math.log(2))
    assert (doubled["a1"], doubled["a2"], doubled["a3"]) == (0.0, 0.0, 0.0)  # 2 > 1.25**3
    off = depth_metrics(1.5 * gt, gt, 0.1, 100.0)
    assert (off["a1"], off["a2"], off["a3"]) == (0.0, 1.0, 1.0)
    scaled = depth_metrics(2 * gt, gt, 0.1, 100.0, median_scaling=True)
    assert scaled["abs_rel"] == pytest.approx(0.0, abs=1e-12)
    assert scaled["median_ratio"] == pytest.approx(0.5)
    within = depth_metrics(1.2 * gt, gt, 0.1, 100.0)
    assert within["a1"] == 1.0
    assert within["sq_rel"] == pytest.approx(float(np.mean(0.04 * gt.reshape(2, -1), axis=1).mean()))


def test_depth_metrics_mask_and_clip() -> None:
    gt = np.full((4, 4), 2.0)
    gt[0] = 0.0  # ignored: not inside (min, max)
    pred = np.full((4, 4), 2.0)
    pred[0] = 50.0
    assert depth_metrics(pred, gt, 0.1, 10.0)["abs_rel"] == 0.0
    far = depth_metrics(np.full((4, 4), 50.0), np.full((4, 4), 5.0), 0.1, 10.0)
    assert far["abs_rel"] == pytest.approx(1.0)  # 50 clipped to 10
    with pytest.raises(ValueError, match="no ground-truth pixel"):
        depth_metrics(pred, np.zeros((4, 4)), 0.1, 10.0)


def test_range_metrics() -> None:
    true = np.array([[1.0, 2.0, 3.5, 0.5]])
    pred = np.array([[1.05, 2.5, 3.5, 0.5]])
    m = range_metrics(pred, true)
    assert m["mae_m"] == pytest.approx(0.55 / 4)
    assert m["abs_rel"] == pytest.approx((0.05 + 0.25) / 4)
    assert m["frac_within_10pct"] == 0.75 and m["n_ranges"] == 4


# --- augmentation and training -------------------------------------------------------------

def test_flip_moves_frame_and_depth_together() -> None:
    gen = torch.Generator().manual_seed(3)
    ramp = torch.linspace(0, 1, 16).expand(8, 3, 4, 16).clone()
    depth = ramp[:, :1] * 3 + 0.5  # depth tied to the pixel's colour
    x, d = random_flip(ramp, depth, gen)
    torch.testing.assert_close(d, x[:, :1] * 3 + 0.5)
    flipped = x[:, 0, 0, 0] > 0.5
    assert 0 < int(flipped.sum()) < 8


def test_colour_jitter_stays_in_range_and_keeps_gray_neutral() -> None:
    gen = torch.Generator().manual_seed(4)
    x = torch.rand(16, 3, 8, 8, generator=gen)
    y = colour_jitter(x, gen)
    assert y.shape == x.shape and float(y.min()) >= 0.0 and float(y.max()) <= 1.0
    changed = (y - x).abs().flatten(1).amax(1) > 1e-6
    assert 0 < int(changed.sum()) < 16  # p = 0.5 per sample
    torch.testing.assert_close(colour_jitter(x, gen, p=0.0), x)
    gray = torch.full((4, 3, 2, 2), 0.5)
    out = colour_jitter(gray, gen, brightness=0.0, contrast=0.0, saturation=0.0, p=1.0)
    torch.testing.assert_close(out, gray, atol=1e-5, rtol=0)  # hue turns leave gray gray


def _synthetic_walls(n: int, h: int = 48, w: int = 64, seed: int = 0):
    """Flat walls at random distances whose gray level encodes the distance."""
    rng = np.random.default_rng(seed)
    dist = rng.uniform(0.5, 3.0, n).astype(np.float32)
    depth = np.broadcast_to(dist[:, None, None], (n, h, w)).copy()
    gray = (255 * (dist - 0.5) / 2.5).astype(np.uint8)
    rgb = np.broadcast_to(gray[:, None, None, None], (n, h, w, 3)).copy()
    return rgb, depth


def test_tiny_training_run_reduces_the_loss() -> None:
    rgb, depth = _synthetic_walls(20)
    model, report = train_depth(rgb, depth, "small", steps=25, batch=4, lr=1e-3,
                                input_size=(64, 64), progress=False, seed=1, val_fraction=0.2)
    assert report["steps"] == 25 and report["n_train"] == 16 and report["n_val"] == 4
    assert report["loss_last"] < 0.5 * report["loss_first"]
    assert report["scale"] == model.scale and math.isfinite(model.scale) and model.scale > 0
    assert set(report["val"]) >= {"abs_rel", "rmse", "a1"}
    assert not model.training
    assert report["input_size"] == [64, 64] and report["frame_size"] == [48, 64]
    assert (model.height, model.width) == (64, 64)


def test_training_fine_tunes_from_a_checkpoint(tmp_path) -> None:
    rgb, depth = _synthetic_walls(6)
    save_depth_checkpoint(tmp_path / "init.pt", build_depth_net("small"))
    _, report = train_depth(rgb, depth, "small", steps=2, batch=2, progress=False,
                            init_weights=str(tmp_path / "init.pt"), augment=False)
    assert report["init_weights"] == str(tmp_path / "init.pt")
    with pytest.raises(ValueError, match="needs x1"):
        train_depth(rgb, depth, "resnet18", steps=1, progress=False,
                    init_weights=str(tmp_path / "init.pt"))


def test_training_rejects_bad_arrays() -> None:
    rgb, depth = _synthetic_walls(4)
    with pytest.raises(ValueError, match="frames_rgb must be uint8"):
        train_depth(rgb.astype(np.float32), depth, steps=1, progress=False)
    with pytest.raises(ValueError, match="frames_depth must be"):
        train_depth(rgb, depth[:, :10], steps=1, progress=False)
