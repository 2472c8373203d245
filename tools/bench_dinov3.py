"""Benchmark: DINOv3 ViT-B/16 on 4 x 3 x 224 x 384, Candle (unidwm) next to transformers eager.

Builds a random-weight ViT-B/16 folder in the Hugging Face layout (once), saves one random input
batch, times transformers' eager forward (torch.inference_mode, f32) and `unidwm bench` on the
same folder and input, in this one run, and prints both medians and their ratio.

  cargo build --release && python tools/bench_dinov3.py [--iters 5]
"""

import argparse
import json
import os
import statistics
import subprocess
import time

import torch
from safetensors.torch import save_file
from transformers import DINOv3ViTConfig, DINOv3ViTModel

from common import ROOT, perturb_
from make_dinov3_fixtures import VIT_B16

OUT = os.path.join(ROOT, "tools", "out")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--iters", type=int, default=5)
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--unidwm", default=os.path.join(ROOT, "target", "release", "unidwm"))
    args = parser.parse_args()

    model_dir = os.path.join(OUT, "dinov3-vitb16-random")
    torch.manual_seed(0)
    if not os.path.exists(os.path.join(model_dir, "model.safetensors")):
        model = DINOv3ViTModel(DINOv3ViTConfig(image_size=224, **VIT_B16))
        perturb_(model, 1)
        model.save_pretrained(model_dir)
    model = DINOv3ViTModel.from_pretrained(model_dir, attn_implementation="eager").eval()
    pixels = torch.randn(args.batch, 3, 224, 384)
    input_path = os.path.join(OUT, "bench_pixels.safetensors")
    save_file({"pixel_values": pixels}, input_path)

    times = []
    with torch.inference_mode():
        model(pixel_values=pixels)  # warm-up
        for _ in range(args.iters):
            t0 = time.perf_counter()
            model(pixel_values=pixels)
            times.append(time.perf_counter() - t0)
    torch_s = statistics.median(times)

    out = subprocess.run(
        [args.unidwm, "bench", "--encoder", model_dir, "--input", input_path, "--iters", str(args.iters)],
        check=True, capture_output=True, text=True,
    )
    ours = json.loads(out.stdout)
    candle_s = ours["median_s"]
    print(f"DINOv3 ViT-B/16, batch {args.batch} x 3 x 224 x 384, f32, {torch.get_num_threads()} threads, median of {args.iters}")
    print(f"  PyTorch {torch.__version__} eager : {torch_s:.3f} s")
    print(f"  unidwm (Candle)         : {candle_s:.3f} s")
    print(f"  ratio unidwm / PyTorch  : {candle_s / torch_s:.2f}x")


if __name__ == "__main__":
    main()
