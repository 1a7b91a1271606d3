"""``zenav depth-train`` and ``zenav depth-eval`` end to end on a few frames: real
rendering, a couple of optimiser steps, the checkpoint, the JSON reports and the plot."""

from __future__ import annotations

import argparse
import json

import pytest
import torch

from deploy.commands import depth_eval, depth_train
from depth_service import load_depth_checkpoint

torch.set_num_threads(1)


def run_command(module, argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    module.add_arguments(parser)
    return module.run(parser.parse_args(argv))


def test_train_then_evaluate_on_the_eval_worlds(tmp_path):
    ckpt, cache = tmp_path / "d.pt", tmp_path / "frames.npz"
    argv = ["--frames", "8", "--val-frames", "4", "--random-worlds", "1", "--steps", "2",
            "--batch", "2", "--band-weight", "1", "--dataset", str(cache), "--out", str(ckpt),
            "--no-progress"]
    assert run_command(depth_train, argv) == 0
    report = json.loads(ckpt.with_suffix(".json").read_text())
    assert (report["frames"], report["val_frames"], report["steps"]) == (8, 4, 2)
    assert report["worlds"] == ["env1", "env2", "random-0"]
    assert not {"eval1", "eval2"} & set(report["worlds"])
    assert len(report["train"]["loss_curve"]) == 2 and report["wall_time_s"] > 0
    for key in ("mae_m", "abs_rel", "frac_within_10pct"):
        assert 0 <= report["val_laser"][key] < 10
    model, meta = load_depth_checkpoint(ckpt)
    assert model.variant == "small" and meta["frames"] == 8 and model.scale > 0
    assert cache.is_file()  # the second run reads the frames back instead of rendering
    assert run_command(depth_train, argv[:-3] + ["--out", str(tmp_path / "e.pt"), "--no-progress"]) == 0

    out, plot = tmp_path / "eval.json", tmp_path / "eval.png"
    assert run_command(depth_eval, ["--weights", str(ckpt), "--frames", "6", "--json", str(out),
                                    "--plot", str(plot), "--no-progress"]) == 0
    result = json.loads(out.read_text())
    assert result["n_frames"] == 6 and result["worlds"] == ["eval1", "eval2"]
    assert result["n_ranges"] == 6 * 10
    assert set(result["per_world"]) == {"eval1", "eval2"}
    for key in ("abs_rel", "sq_rel", "rmse", "a1"):
        assert key in result["image"]
    assert set(result["meets_targets"]) == {"mae_m", "abs_rel", "image_abs_rel"}
    assert plot.stat().st_size > 10_000


def test_eval_names_a_missing_weights_file(tmp_path):
    from depth_service import WeightsError

    with pytest.raises(WeightsError, match="no such file"):
        run_command(depth_eval, ["--weights", str(tmp_path / "none.pt"), "--frames", "2",
                                 "--json", str(tmp_path / "x.json")])
