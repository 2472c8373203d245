"""GEMM micro-benchmark: unidwm's bf16 kernels (and its f32 GEMM) next to torch.matmul in bf16
and f32 on DINOv3-B's MLP shapes, in this one run. The two sides alternate for `--rounds`
rounds so that a busy host slows both alike; medians over all rounds, GFLOP/s and the ratio
ours / torch per precision.

  cargo build --release --example bf16_gemm_bench && python tools/bench_gemm.py [--rounds 3]
"""

import argparse
import json
import os
import statistics
import subprocess
import time

import torch

from common import ROOT

SHAPES = [(1344, 768, 3072), (1344, 3072, 768)]


def torch_seconds(m, k, n, dtype, iters):
    a = torch.randn(m, k).to(dtype)
    b = (torch.randn(k, n) * 0.02).to(dtype)
    for _ in range(2):
        a @ b
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--iters", type=int, default=10)
    parser.add_argument("--bench", default=os.path.join(ROOT, "target", "release", "examples", "bf16_gemm_bench"))
    args = parser.parse_args()
    ours = {}
    theirs = {}
    for _ in range(args.rounds):
        for m, k, n in SHAPES:
            out = subprocess.run([args.bench, "--iters", str(args.iters), f"{m}x{k}x{n}"],
                                 check=True, capture_output=True, text=True).stdout
            for line in out.splitlines():
                r = json.loads(line)
                ours.setdefault((m, k, n, r["kernel"]), []).append(r["median_s"])
            for name, dtype in [("f32", torch.float32), ("bf16", torch.bfloat16)]:
                theirs.setdefault((m, k, n, name), []).append(torch_seconds(m, k, n, dtype, args.iters))
    print(f"GEMM, {torch.get_num_threads()} threads, torch {torch.__version__}, "
          f"median over {args.rounds} rounds x {args.iters} iterations")
    for m, k, n in SHAPES:
        flop = 2.0 * m * k * n
        t32 = statistics.median(theirs[(m, k, n, "f32")])
        t16 = statistics.median(theirs[(m, k, n, "bf16")])
        print(f"  ({m}x{k})({k}x{n}): torch f32 {flop / t32 / 1e9:.0f} GFLOP/s, torch bf16 {flop / t16 / 1e9:.0f} GFLOP/s")
        for kernel in ["f32", "amx", "avx512-bf16"]:
            if (m, k, n, kernel) not in ours:
                continue
            s = statistics.median(ours[(m, k, n, kernel)])
            ref = t32 if kernel == "f32" else t16
            print(f"    unidwm {kernel:<12} {flop / s / 1e9:6.0f} GFLOP/s, "
                  f"{'torch f32' if kernel == 'f32' else 'torch bf16'} / unidwm speed ratio: "
                  f"unidwm is {ref / s:.2f}x torch")


if __name__ == "__main__":
    main()
