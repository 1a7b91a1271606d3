"""Size and CPU speed of the depth network variants (the figures behind the "small"
default). Prints ONE JSON object.

    python bench/depth_model.py [--threads 1] [--repeats 10]

Per variant: parameters, fp32 checkpoint size (MB), input size, and the median forward
time (ms, inference mode, random input at the variant's input size) at batch 1 and 8,
with frames/s; ``ratio_small_vs_resnet18_fps_b{1,8}`` compares the two.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

from depth_service.model import VARIANTS, build_depth_net


def forward_ms(model: torch.nn.Module, batch: int, height: int, width: int, repeats: int) -> float:
    """Median wall time of one forward pass, milliseconds (after one warm-up pass)."""
    x = torch.rand(batch, 3, height, width)
    times = []
    with torch.inference_mode():
        model(x)
        for _ in range(repeats):
            t0 = time.perf_counter()
            model(x)
            times.append(time.perf_counter() - t0)
    return 1000.0 * statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--repeats", type=int, default=10, help="timed passes per figure")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    out: dict[str, float | int | str] = {"torch": torch.__version__, "threads": args.threads}
    for name, v in VARIANTS.items():
        model = build_depth_net(name).eval()
        params = sum(p.numel() for p in model.parameters())
        out[f"{name}_parameters"] = params
        out[f"{name}_checkpoint_mb"] = round(4 * params / 1e6, 2)
        out[f"{name}_input"] = f"{v.width}x{v.height}"
        for b in (1, 8):
            ms = forward_ms(model, b, v.height, v.width, args.repeats)
            out[f"{name}_forward_ms_b{b}"] = round(ms, 2)
            out[f"{name}_frames_per_s_b{b}"] = round(1000.0 * b / ms, 1)
    for b in (1, 8):
        out[f"ratio_small_vs_resnet18_fps_b{b}"] = round(
            out[f"small_frames_per_s_b{b}"] / out[f"resnet18_frames_per_s_b{b}"], 1)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
