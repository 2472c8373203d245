"""Benchmark: DC-AE f32c32-in-1.0 encoder on 4 x 3 x 224 x 384 and decoder on the resulting
4 x 32 x 7 x 12 latent, Candle (unidwm) next to diffusers eager, in this one run.

Builds a random-weight f32c32-in-1.0 folder in the diffusers layout (once, shared with
`make_dcae_fixtures.py --full`), saves one random input batch, times diffusers' `encode` and
`decode` (torch.inference_mode) in f32 and under `torch.autocast("cpu", dtype=torch.bfloat16)`,
and `unidwm bench --precision auto` (the default), `f32`, `bf16` and `int8` (where the CPU has a
kernel) on the same folder and input, and prints the medians, each of ours as a ratio to
PyTorch's faster setting. Then runs the depthwise-convolution micro-benchmark (ours vs Candle's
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
    parser.add_argument("--no-autocast", action="store_true",
                        help="skip PyTorch's bf16 autocast (minutes per call on a CPU without "
                             "bf16 instructions, where it is far the slowest); said in the output")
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
    if not args.no_autocast:
        _, torch_enc16, torch_dec16 = torch_times(True)
    del model

    def ours(precision):
        out = subprocess.run(
            [args.unidwm, "bench", "--encoder", model_dir, "--input", input_path,
             "--iters", str(args.iters), "--precision", precision],
            capture_output=True, text=True,
        )
        if out.returncode != 0:
            return None
        r = json.loads(out.stdout)
        return r["median_s"], r["decode_median_s"], r["kernel"]

    print(f"DC-AE f32c32-in-1.0, encoder {tuple(pixels.shape)} -> decoder {tuple(latent.shape)}, "
          f"{torch.get_num_threads()} threads, median of {args.iters}; PyTorch {torch.__version__}")
    theirs = {"encoder": {"f32 eager": torch_enc}, "decoder": {"f32 eager": torch_dec}}
    if args.no_autocast:
        print("  PyTorch bf16 autocast: skipped (--no-autocast)")
    else:
        theirs["encoder"]["bf16 autocast"] = torch_enc16
        theirs["decoder"]["bf16 autocast"] = torch_dec16
    results = {precision: ours(precision) for precision in ("auto", "f32", "bf16", "int8")}
    for part, times in theirs.items():
        fastest = min(times, key=times.get)
        for name, t in times.items():
            print(f"  {part}: PyTorch {name} {t:.3f} s" + ("  (fastest)" if name == fastest else ""))
        for precision, result in results.items():
            if result is None:
                print(f"  {part}: unidwm --precision {precision}: not run here (no {precision} kernel)")
                continue
            t = result[0] if part == "encoder" else result[1]
            print(f"  {part}: unidwm --precision {precision} ({result[2]}) {t:.3f} s, "
                  f"{t / times[fastest]:.2f}x PyTorch's fastest ({fastest})")

    if os.path.exists(args.depthwise_bench):
        print(subprocess.run([args.depthwise_bench], check=True, capture_output=True, text=True).stdout, end="")
    else:
        print(f"  (depthwise micro-benchmark skipped: build it with "
              f"`cargo build --release --example depthwise_bench`)")


if __name__ == "__main__":
    main()
