"""Benchmark: DC-AE f32c32-in-1.0 encoder on 4 x 3 x 224 x 384 and decoder on the resulting
4 x 32 x 7 x 12 latent, Candle (unidwm) next to diffusers eager, in this one run.

Builds a random-weight f32c32-in-1.0 folder in the diffusers layout (once, shared with
`make_dcae_fixtures.py --full`), saves one random input batch, times diffusers' `encode` and
`decode` (torch.inference_mode) in f32 and under `torch.autocast("cpu", dtype=torch.bfloat16)`,
and `unidwm bench --precision auto` (the default), `f32`, `bf16` and `int8` (where the CPU has a
kernel) on the same folder and input, and prints the medians, each of ours as a ratio to
PyTorch's faster setting in the same round (`--rounds`). Then runs the depthwise-convolution micro-benchmark (ours vs Candle's
grouped conv2d) when its example binary is built.

  cargo build --release --bin unidwm --example depthwise_bench && python tools/bench_dcae.py [--iters 3] [--rounds 2]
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

from common import ROOT, round_ratios
from make_dcae_fixtures import F32C32_IN_1_0, OUT, make_model


def timed(fn, iters):
    out = fn()  # warm-up
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return out, statistics.median(times)


PRECISIONS = ("auto", "f32", "bf16", "int8")


def kernel_name(report: dict) -> str:
    """The kernel a report ran, and the one for what int8 left unquantised where it differs."""
    rest = report.get("unquantized_kernel")
    return report["kernel"] + (f" + {rest}" if rest and rest != report["kernel"] else "")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--iters", type=int, default=3)
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("--precisions", default=",".join(PRECISIONS),
                        help="ours to time, comma-separated (fewer make shorter rounds)")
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

    def torch_median(fn, autocast):
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
            return timed(fn, args.iters)[1]

    with torch.inference_mode():
        latent = model.encode(pixels).latent
    torch_settings = {"f32 eager": False} if args.no_autocast else {"f32 eager": False, "bf16 autocast": True}
    parts = {
        "encoder": lambda: model.encode(pixels).latent,
        "decoder": lambda: model.decode(latent).sample,
    }

    def ours(precision):
        out = subprocess.run(
            [args.unidwm, "bench", "--encoder", model_dir, "--input", input_path,
             "--iters", str(args.iters), "--precision", precision],
            capture_output=True, text=True,
        )
        if out.returncode != 0:
            return None
        r = json.loads(out.stdout)
        return {"encoder": r["median_s"], "decoder": r["decode_median_s"]}, kernel_name(r)

    # Every setting once a round, ours right after PyTorch's, and each ratio taken within its
    # round (as bench_dinov3.py does).
    theirs = {part: {name: [] for name in torch_settings} for part in parts}
    precisions = args.precisions.split(",")
    mine = {part: {p: [] for p in precisions} for part in parts}
    kernels = {}
    for _ in range(args.rounds):
        for part, fn in parts.items():
            for name, autocast in torch_settings.items():
                theirs[part][name].append(torch_median(fn, autocast))
        for precision in precisions:
            result = ours(precision)
            if result is None:
                kernels[precision] = None
                continue
            times, kernels[precision] = result
            for part in parts:
                mine[part][precision].append(times[part])
    del model

    print(f"DC-AE f32c32-in-1.0, encoder {tuple(pixels.shape)} -> decoder {tuple(latent.shape)}, "
          f"{torch.get_num_threads()} threads, median of {args.iters} per round, {args.rounds} "
          f"rounds; PyTorch {torch.__version__}")
    if args.no_autocast:
        print("  PyTorch bf16 autocast: skipped (--no-autocast)")
    for part in parts:
        medians = {name: statistics.median(ts) for name, ts in theirs[part].items()}
        fastest = min(medians, key=medians.get)
        for name, t in medians.items():
            print(f"  {part}: PyTorch {name} {t:.3f} s" + ("  (fastest)" if name == fastest else ""))
        for precision in precisions:
            if kernels.get(precision) is None:
                print(f"  {part}: unidwm --precision {precision}: not run here (no {precision} kernel)")
                continue
            times = mine[part][precision]
            ratios = round_ratios(theirs[part], times)
            print(f"  {part}: unidwm --precision {precision} ({kernels[precision]}) "
                  f"{statistics.median(times):.3f} s, {statistics.median(ratios):.2f}x PyTorch's "
                  f"fastest of the same round (rounds: {', '.join(f'{r:.2f}' for r in ratios)})")

    if os.path.exists(args.depthwise_bench):
        print(subprocess.run([args.depthwise_bench], check=True, capture_output=True, text=True).stdout, end="")
    else:
        print(f"  (depthwise micro-benchmark skipped: build it with "
              f"`cargo build --release --example depthwise_bench`)")


if __name__ == "__main__":
    main()
