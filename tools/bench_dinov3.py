"""Benchmark: DINOv3 ViT-B/16 on 4 x 3 x 224 x 384, Candle (unidwm) next to transformers.

Builds a random-weight ViT-B/16 folder in the Hugging Face layout (once), saves one random input
batch and times, in this one run, on the same folder and input:

* f32: transformers eager (torch.inference_mode) and `unidwm bench --precision f32`;
* bf16: transformers with SDPA under `torch.autocast("cpu", dtype=torch.bfloat16)` and
  `unidwm bench --precision bf16` (bf16 GEMMs on AMX / AVX512-BF16, f32 accumulation);

and prints the medians and the ratios unidwm / PyTorch per precision.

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

    def torch_median(model, autocast):
        times = []
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
            model(pixel_values=pixels)  # warm-up
            for _ in range(args.iters):
                t0 = time.perf_counter()
                model(pixel_values=pixels)
                times.append(time.perf_counter() - t0)
        return statistics.median(times)

    torch_f32 = torch_median(model, False)
    sdpa = DINOv3ViTModel.from_pretrained(model_dir, attn_implementation="sdpa").eval()
    torch_bf16 = torch_median(sdpa, True)
    del model, sdpa

    def ours(precision):
        out = subprocess.run(
            [args.unidwm, "bench", "--encoder", model_dir, "--input", input_path,
             "--iters", str(args.iters), "--precision", precision],
            check=True, capture_output=True, text=True,
        )
        return json.loads(out.stdout)

    f32, bf16 = ours("f32"), ours("bf16")
    print(f"DINOv3 ViT-B/16, batch {args.batch} x 3 x 224 x 384, {torch.get_num_threads()} threads, "
          f"median of {args.iters}")
    print(f"  f32 : PyTorch {torch.__version__} eager {torch_f32:.3f} s, unidwm {f32['median_s']:.3f} s, "
          f"ratio {f32['median_s'] / torch_f32:.2f}x")
    print(f"  bf16: PyTorch autocast + SDPA {torch_bf16:.3f} s, unidwm ({bf16['kernel']}) "
          f"{bf16['median_s']:.3f} s, ratio {bf16['median_s'] / torch_bf16:.2f}x")
    print(f"  unidwm bf16 / f32: {bf16['median_s'] / f32['median_s']:.2f}x")


if __name__ == "__main__":
    main()
