"""GEMM micro-benchmark: unidwm's f32 GEMM and every bf16 and int8 kernel this CPU has, next to
torch.matmul in f32 and bf16 and torch's dynamically quantised int8 linear layer
(`quantize_dynamic`, activations rounded per call as ours are) on DINOv3-B's MLP shapes, in
this one run. The two sides alternate for `--rounds` rounds so that a busy host slows both
alike; medians over all rounds, GFLOP/s, and each of our kernels' time against torch's
fastest setting of the same shape (our time / theirs: below 1 we are faster).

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


def torch_int8_seconds(m, k, n, iters):
    """One `nn.Linear` (no bias) through `quantize_dynamic`: int8 weights, activations rounded
    per call, as `--precision int8` runs a linear layer."""
    layer = torch.nn.Linear(k, n, bias=False)
    with torch.no_grad():
        layer.weight.mul_(0.02 / layer.weight.std())
    q = torch.ao.quantization.quantize_dynamic(torch.nn.Sequential(layer), {torch.nn.Linear}, dtype=torch.qint8)
    a = torch.randn(m, k)
    with torch.no_grad():
        for _ in range(2):
            q(a)
        times = []
        for _ in range(iters):
            t0 = time.perf_counter()
            q(a)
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
            theirs.setdefault((m, k, n, "int8"), []).append(torch_int8_seconds(m, k, n, args.iters))
    print(f"GEMM, {torch.get_num_threads()} threads, torch {torch.__version__}, "
          f"median over {args.rounds} rounds x {args.iters} iterations")
    for m, k, n in SHAPES:
        flop = 2.0 * m * k * n
        torch_s = {name: statistics.median(theirs[(m, k, n, name)]) for name in ["f32", "bf16", "int8"]}
        fastest = min(torch_s, key=torch_s.get)
        print(f"  ({m}x{k})({k}x{n}): torch " + ", ".join(
            f"{name} {flop / t / 1e9:.0f}" for name, t in torch_s.items()) + f" GFLOP/s (fastest: {fastest})")
        kernels = sorted({key[3] for key in ours if key[:3] == (m, k, n)})
        for kernel in kernels:
            s = statistics.median(ours[(m, k, n, kernel)])
            print(f"    unidwm {kernel:<12} {flop / s / 1e9:6.0f} GFLOP/s, "
                  f"{s / torch_s[fastest]:.2f}x torch {fastest}'s time")

if __name__ == "__main__":
    main()
