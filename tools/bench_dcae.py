"""Benchmark: DC-AE f32c32-in-1.0 encoder on 4 x 3 x 224 x 384 and decoder on the resulting
4 x 32 x 7 x 12 latent, Candle (unidwm) next to diffusers eager, in this one run.

Builds a random-weight f32c32-in-1.0 folder in the diffusers layout (once, shared with
`make_dcae_fixtures.py --full`), saves one random input batch, times diffusers' `encode` and
`decode` (torch.inference_mode) in f32 and under `torch.autocast("cpu", dtype=torch.bfloat16)`,
and `unidwm bench --precision f32` and `--precision bf16` on the same folder and input, and prints
the medians and the ratios unidwm / PyTorch per precision. Then runs the depthwise-convolution micro-benchmark (ours vs Candle's
grouped conv2d) when its example binary is built.

  cargo build --release --bin unidwm --example depthwise_bench && python tools/bench_dcae.py [--iters 3]
"""

import argparse
import json
import os
import statistics
import subprocess
import time

import torch
from diffusers import AutoencoderDC
from safetensors.torch import save_file

from common import ROOT
from make_dcae_fixtures import F32C32_IN_1_0, OUT, make_model


def timed(fn, iters):
    out = fn()  # warm-up
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return out, statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--iters", type=int, default=3)
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--unidwm", default=os.path.join(ROOT, "target", "release", "unidwm"))
    parser.add_argument("--depthwise-bench",
                        default=os.path.join(ROOT, "target", "release", "examples", "depthwise_bench"))
    args = parser.parse_args()

    model_dir = os.path.join(OUT, "dc-ae-f32c32-in-1.0-random")
    if not os.path.exists(os.path.join(model_dir, "diffusion_pytorch_model.safetensors")):
        make_model(F32C32_IN_1_0, seed=500, out_dir=model_dir)
    model = AutoencoderDC.from_pretrained(model_dir).eval()
    pixels = torch.rand(args.batch, 3, 224, 384, generator=torch.Generator().manual_seed(0)) * 2 - 1
    input_path = os.path.join(OUT, "bench_dcae_pixels.safetensors")
    save_file({"pixel_values": pixels}, input_path)

    def torch_times(autocast):
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
            latent, enc = timed(lambda: model.encode(pixels).latent, args.iters)
            _, dec = timed(lambda: model.decode(latent).sample, args.iters)
        return latent, enc, dec

    latent, torch_enc, torch_dec = torch_times(False)
    _, torch_enc16, torch_dec16 = torch_times(True)
    del model

    def ours(precision):
        out = subprocess.run(
            [args.unidwm, "bench", "--encoder", model_dir, "--input", input_path,
             "--iters", str(args.iters), "--precision", precision],
            check=True, capture_output=True, text=True,
        )
        r = json.loads(out.stdout)
        return r["median_s"], r["decode_median_s"], r["kernel"]

    enc, dec, _ = ours("f32")
    enc16, dec16, kernel = ours("bf16")
    print(f"DC-AE f32c32-in-1.0, encoder {tuple(pixels.shape)} -> decoder {tuple(latent.shape)}, "
          f"{torch.get_num_threads()} threads, median of {args.iters}")
    for part, t32, o32, t16, o16 in [("encoder", torch_enc, enc, torch_enc16, enc16),
                                     ("decoder", torch_dec, dec, torch_dec16, dec16)]:
        print(f"  {part} f32 : PyTorch {torch.__version__} eager {t32:.3f} s, unidwm {o32:.3f} s, "
              f"ratio {o32 / t32:.2f}x")
        print(f"  {part} bf16: PyTorch autocast {t16:.3f} s, unidwm ({kernel}) {o16:.3f} s, "
              f"ratio {o16 / t16:.2f}x")

    if os.path.exists(args.depthwise_bench):
        print(subprocess.run([args.depthwise_bench], check=True, capture_output=True, text=True).stdout, end="")
    else:
        print(f"  (depthwise micro-benchmark skipped: build it with "
              f"`cargo build --release --example depthwise_bench`)")


if __name__ == "__main__":
    main()
