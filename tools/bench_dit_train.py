"""Training-step benchmark: the frame DiT's and the trajectory DiT's forward and backward pass at
stage 2's shapes (the `sim` preset: width 128, depth 4, 4 heads, batches of 64 sequences of 5
frames of 29 tokens), unidwm's (examples/dit_train_bench.rs) next to the same architecture in
PyTorch eager, in f32 and under bf16 autocast, on the same shapes in this one run. The sides
alternate for `--rounds` rounds so that a busy host slows both alike; medians of all rounds,
and the ratio against PyTorch's faster setting.

  cargo build --release --example dit_train_bench && python tools/bench_dit_train.py [--rounds 3]
"""

import argparse
import contextlib
import json
import math
import statistics
import subprocess
import os
import time

import torch
import torch.nn.functional as F
from torch import nn

from common import ROOT

BATCH, TOKENS, HISTORY, LATENT, WIDTH, DEPTH, HEADS, POSES = 64, 29, 4, 128, 128, 4, 4, 8


def sincos(positions: torch.Tensor, dim: int) -> torch.Tensor:
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float64) / half)
    angles = positions.double()[:, None] * freqs[None]
    return torch.cat([angles.sin(), angles.cos()], -1).float()


class DitBlock(nn.Module):
    """AdaLN-Zero DiT block, as src/models/blocks.rs (`DitBlock`)."""

    def __init__(self, d: int):
        super().__init__()
        self.qkv, self.proj = nn.Linear(d, 3 * d), nn.Linear(d, d)
        self.fc1, self.fc2 = nn.Linear(d, 4 * d), nn.Linear(4 * d, d)
        self.modulation = nn.Linear(d, 6 * d)
        self.d = d

    def forward(self, x, cond, causal):
        sh1, sc1, g1, sh2, sc2, g2 = self.modulation(cond).chunk(6, -1)
        h = F.layer_norm(x, (self.d,), eps=1e-6) * (1 + sc1) + sh1
        lead, s = h.shape[:-2], h.shape[-2]
        qkv = self.qkv(h).reshape(-1, s, 3, HEADS, self.d // HEADS).permute(2, 0, 3, 1, 4)
        o = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2], is_causal=causal)
        x = x + g1 * self.proj(o.transpose(1, 2).reshape(*lead, s, self.d))
        h = F.layer_norm(x, (self.d,), eps=1e-6) * (1 + sc2) + sh2
        return x + g2 * self.fc2(F.gelu(self.fc1(h), approximate="tanh"))


class Final(nn.Module):
    def __init__(self, d: int, out: int):
        super().__init__()
        self.modulation, self.linear, self.d = nn.Linear(d, 2 * d), nn.Linear(d, out), d

    def forward(self, x, cond):
        shift, scale = self.modulation(cond).chunk(2, -1)
        return self.linear(F.layer_norm(x, (self.d,), eps=1e-6) * (1 + scale) + shift)


class TimeEmbed(nn.Module):
    def __init__(self, d: int):
        super().__init__()
        self.fc1, self.fc2 = nn.Linear(256, d), nn.Linear(d, d)

    def forward(self, t):
        return self.fc2(F.silu(self.fc1(sincos(t * 1000.0, 256))))


class FrameDit(nn.Module):
    """src/models/frame_dit.rs, the joint form (`velocity_joint`) that training runs."""

    def __init__(self):
        super().__init__()
        d = WIDTH
        self.in_proj, self.t_embed, self.nav = nn.Linear(LATENT, d), TimeEmbed(d), nn.Linear(4, d)
        self.spatial = nn.ModuleList(DitBlock(d) for _ in range(DEPTH))
        self.temporal = nn.ModuleList(DitBlock(d) for _ in range(DEPTH))
        self.final = Final(d, LATENT)
        frames = HISTORY + 1
        self.register_buffer("pos", sincos(torch.arange(TOKENS), d)[None] + sincos(torch.arange(frames), d)[:, None])

    def forward(self, history, x, taus, command):
        b, n = history.shape[:2]
        per_frame = torch.cat([torch.ones(b, n), taus[:, None]], 1).reshape(-1)
        cond = F.silu(self.t_embed(per_frame).reshape(b, n + 1, -1) + self.nav(command)[:, None])
        h = self.in_proj(torch.cat([history, x], 1)) + self.pos
        for spatial, temporal in zip(self.spatial, self.temporal):
            h = spatial(h, cond[:, :, None], False)
            h = temporal(h.transpose(1, 2), cond[:, None], True).transpose(1, 2)
        return self.final(h[:, n:], cond[:, n:, None])


class TrajectoryDit(nn.Module):
    """src/models/trajectory_dit.rs: latent tokens and pose tokens in single-stream blocks."""

    def __init__(self):
        super().__init__()
        d = WIDTH
        self.cond_proj, self.pose_in = nn.Linear(LATENT, d), nn.Linear(3, d)
        self.pose_pos = nn.Parameter(torch.randn(POSES, d) * 0.02)
        self.t_embed, self.command = TimeEmbed(d), nn.Linear(4, d)
        self.ego1, self.ego2 = nn.Linear(4 * HISTORY, d), nn.Linear(d, d)
        self.blocks = nn.ModuleList(DitBlock(d) for _ in range(DEPTH))
        self.final = Final(d, 3)
        self.register_buffer("pos", sincos(torch.arange(TOKENS), d))

    def forward(self, frame, ego, x, taus, command):
        tokens = self.cond_proj(frame) + self.pos
        ego = self.ego2(F.silu(self.ego1(ego[..., :4].reshape(ego.shape[0], -1))))
        h = torch.cat([tokens, self.pose_in(x) + self.pose_pos], 1)
        cond = F.silu(self.command(command) + self.t_embed(taus) + ego)[:, None]
        for block in self.blocks:
            h = block(h, cond, False)
        return self.final(h[:, TOKENS:], cond)


def torch_seconds(model, inputs, target, bf16: bool, reps: int):
    forward, backward = [], []
    for rep in range(reps + 1):
        model.zero_grad(set_to_none=True)
        t0 = time.perf_counter()
        ctx = torch.autocast("cpu", dtype=torch.bfloat16) if bf16 else contextlib.nullcontext()
        with ctx:
            loss = F.mse_loss(model(*inputs).float(), target)
        t1 = time.perf_counter()
        loss.backward()
        if rep > 0:
            forward.append(t1 - t0)
            backward.append(time.perf_counter() - t1)
    return statistics.median(forward), statistics.median(backward)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--bench", default=os.path.join(ROOT, "target", "release", "examples", "dit_train_bench"))
    args = parser.parse_args()
    torch.manual_seed(0)
    command = F.one_hot(torch.arange(BATCH) % 4, 4).float()
    taus = (torch.arange(BATCH) + 0.5) / BATCH
    cases = {
        "frame_dit": (FrameDit(), (torch.randn(BATCH, HISTORY, TOKENS, LATENT), torch.randn(BATCH, 1, TOKENS, LATENT), taus, command),
                      torch.randn(BATCH, 1, TOKENS, LATENT)),
        "trajectory_dit": (TrajectoryDit(), (torch.randn(BATCH, TOKENS, LATENT), torch.randn(BATCH, HISTORY, 8), torch.randn(BATCH, POSES, 3), taus, command),
                           torch.randn(BATCH, POSES, 3)),
    }
    ours, theirs = {}, {}
    for _ in range(args.rounds):
        out = subprocess.run([args.bench, str(args.reps)], check=True, capture_output=True, text=True).stdout
        for line in out.splitlines():
            r = json.loads(line)
            ours.setdefault(r["model"], []).append(r["forward_s"] + r["backward_s"])
        for name, (model, inputs, target) in cases.items():
            for setting, bf16 in [("f32", False), ("bf16 autocast", True)]:
                f, b = torch_seconds(model, inputs, target, bf16, args.reps)
                theirs.setdefault((name, setting), []).append(f + b)
    print(f"DiT training step (forward + backward), batch {BATCH}, {torch.get_num_threads()} threads, "
          f"torch {torch.__version__} eager; median of {args.rounds} rounds x {args.reps} steps")
    for name in cases:
        t_ours = statistics.median(ours[name])
        settings = {s: statistics.median(theirs[(name, s)]) for s in ["f32", "bf16 autocast"]}
        best = min(settings, key=settings.get)
        torch_part = ", ".join(f"torch {s} {t:.3f} s" for s, t in settings.items())
        print(f"  {name}: unidwm {t_ours:.3f} s; {torch_part}; "
              f"unidwm / torch {best} = {t_ours / settings[best]:.2f} (below 1: unidwm faster)")


if __name__ == "__main__":
    main()
