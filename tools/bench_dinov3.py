"""Benchmark: DINOv3 ViT-B/16 on 4 x 3 x 224 x 384, Candle (unidwm) next to transformers.

Builds a random-weight ViT-B/16 folder in the Hugging Face layout (once), saves one random input
batch and times, in this one run, on the same folder and input:

* PyTorch: transformers f32 eager, f32 SDPA, and SDPA under
  `torch.autocast("cpu", dtype=torch.bfloat16)` (torch.inference_mode);
* unidwm: `unidwm bench --precision auto` (the default: the kernel chosen by measurement), `f32`,
  `bf16` (bf16 GEMMs on AMX / AVX512-BF16, f32 accumulation) and `int8` (dynamically quantised
  linear layers on AVX2 or VNNI); each said not to run on a CPU without its kernel;

each setting once a round, and prints each median over the rounds and each of ours as the median
of its ratios to PyTorch's fastest setting in the same round.

  cargo build --release && python tools/bench_dinov3.py [--iters 5] [--rounds 3]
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

from common import ROOT, perturb_, round_ratios
from make_dinov3_fixtures import VIT_B16

OUT = os.path.join(ROOT, "tools", "out")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--iters", type=int, default=5)
    parser.add_argument("--rounds", type=int, default=3)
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

    sdpa = DINOv3ViTModel.from_pretrained(model_dir, attn_implementation="sdpa").eval()
    torch_settings = {
        "f32 eager": (model, False),
        "f32 SDPA": (sdpa, False),
        "bf16 autocast + SDPA": (sdpa, True),
    }

    def ours(precision):
        out = subprocess.run(
            [args.unidwm, "bench", "--encoder", model_dir, "--input", input_path,
             "--iters", str(args.iters), "--precision", precision],
            capture_output=True, text=True,
        )
        if out.returncode != 0:
            return None, out.stderr.strip().splitlines()[-1:]
        return json.loads(out.stdout), None

    # Every setting once a round, ours right after PyTorch's: the host's load drifts by 2-4x
    # over minutes, so each ratio is taken within its round and the ratios' median reported.
    torch_rounds = {name: [] for name in torch_settings}
    our_rounds = {p: [] for p in PRECISIONS}
    kernels, errors = {}, {}
    for _ in range(args.rounds):
        for name, (m, autocast) in torch_settings.items():
            torch_rounds[name].append(torch_median(m, autocast))
        for precision in PRECISIONS:
            report, error = ours(precision)
            if report is None:
                errors[precision] = error
                continue
            kernels[precision] = report["kernel"]
            our_rounds[precision].append(report["median_s"])
    del model, sdpa
    print_report(args, torch_rounds, our_rounds, kernels, errors)


PRECISIONS = ("auto", "f32", "bf16", "int8")


def print_report(args, torch_rounds, our_rounds, kernels, errors) -> None:
    """Medians over the rounds, and each of ours against PyTorch's fastest in the same round."""
    medians = {name: statistics.median(ts) for name, ts in torch_rounds.items()}
    fastest = min(medians, key=medians.get)
    print(f"DINOv3 ViT-B/16, batch {args.batch} x 3 x 224 x 384, {torch.get_num_threads()} threads, "
          f"median of {args.iters} per round, {args.rounds} rounds; PyTorch {torch.__version__}")
    for name, t in medians.items():
        print(f"  PyTorch {name}: {t:.3f} s" + ("  (fastest)" if name == fastest else ""))
    for precision in PRECISIONS:
        if precision in errors:
            print(f"  unidwm --precision {precision}: not run here ({' '.join(errors[precision])})")
            continue
        times = our_rounds[precision]
        ratios = round_ratios(torch_rounds, times)
        print(f"  unidwm --precision {precision} ({kernels[precision]}): "
              f"{statistics.median(times):.3f} s, {statistics.median(ratios):.2f}x PyTorch's fastest "
              f"of the same round (rounds: {', '.join(f'{r:.2f}' for r in ratios)})")


if __name__ == "__main__":
    main()
