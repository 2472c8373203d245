"""What can a planner read from a run's world states? Fits the same small MLP regressor
(2 x 256, ReLU, AdamW, cosine decay) from several inputs to the 8 future poses of a run's
stage-2 sequences, on all but the last HELD_OUT of them, and prints the held-out ADE (m) next
to the ADE on fitted sequences (a gap means memorising).

    cargo run --release --example dump_world_states -- MODEL_DIR RUN/checkpoint/stage2_latents 4000 z.safetensors
    python3 tools/probe_planner_inputs.py z.safetensors

Inputs: the ego status (velocity, acceleration) of the 4 history frames, or of the current one;
z's ego token of the current frame, or of all 4; z's current frame (all tokens); z's current frame
plus the ego history. Every input also gets the command one-hot.
"""

import argparse

import torch
from safetensors.torch import load_file

POSE_SCALE = torch.tensor([20.0, 5.0, 0.5])  # the trajectory DiT's (x, y, heading) scale


def inputs(d):
    z, ego, cmd = d["z"], d["ego"], d["command"]
    n = z.shape[0]
    ego_history = ego[:, :4, :4].reshape(n, -1)
    return {
        "ego status, 4 frames": ego_history,
        "ego status, current frame": ego[:, 3, :4],
        "z ego token, current frame": z[:, 3, -1],
        "z ego tokens, 4 frames": z[:, :4, -1].reshape(n, -1),
        "z, current frame": z[:, 3].reshape(n, -1),
        "z current frame + ego status": torch.cat([z[:, 3].reshape(n, -1), ego_history], 1),
    }, cmd


def ade(pred, future):
    xy = (pred.reshape(-1, 8, 3) * POSE_SCALE)[..., :2]
    return (xy - future[..., :2]).norm(dim=-1).mean().item()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("dump")
    ap.add_argument("--held-out", type=int, default=500)
    ap.add_argument("--steps", type=int, default=3000)
    args = ap.parse_args()
    torch.set_num_threads(1)
    d = load_file(args.dump)
    future = d["future"]
    n = future.shape[0]
    fit, held = slice(0, n - args.held_out), slice(n - args.held_out, n)
    y = (future / POSE_SCALE).reshape(n, -1)
    features, cmd = inputs(d)
    for name, x in features.items():
        x = torch.cat([x, cmd], 1)
        x = (x - x[fit].mean(0)) / (x[fit].std(0) + 1e-6)
        y_mean = y[fit].mean(0)
        torch.manual_seed(0)
        net = torch.nn.Sequential(
            torch.nn.Linear(x.shape[1], 256), torch.nn.ReLU(),
            torch.nn.Linear(256, 256), torch.nn.ReLU(),
            torch.nn.Linear(256, 24),
        )
        opt = torch.optim.AdamW(net.parameters(), 1e-3, weight_decay=1e-2)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, args.steps)
        for _ in range(args.steps):
            idx = torch.randint(0, n - args.held_out, (256,))
            loss = ((net(x[idx]) + y_mean - y[idx]) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
        with torch.no_grad():
            fitted = ade(net(x[: args.held_out]) + y_mean, future[: args.held_out])
            held_out = ade(net(x[held]) + y_mean, future[held])
        print(f"{name:30s} held-out ADE {held_out:.3f}  fitted {fitted:.3f}", flush=True)


if __name__ == "__main__":
    main()
