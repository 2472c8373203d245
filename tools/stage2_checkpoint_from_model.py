"""Assemble a stage-2 training checkpoint from a packed model directory.

By default the checkpoint stands at stage 2 step 0: `unidwm train --out OUT --resume` then
trains only stage 2 (the DiTs, from fresh weights) on the packed model's stage-0 autoencoder
and stage-1 encoder and decoders, read back to f32. Stage 2 rounds its frozen inputs to the
shipped dtype, so this computes what the whole recipe's stage 2 would on those stages 0 and 1.

With `--stage2-done STEPS` the checkpoint stands at the end of stage 2's STEPS joint steps,
with the packed DiTs as both the weights and their moving average (decay `--ema-decay`, 0.99 by
default): `unidwm train --out OUT --resume --stage2-steps STEPS --frame-refine-steps N` then runs
only the frame refinement, which starts from that average.

    python tools/stage2_checkpoint_from_model.py weights/default OUT [--stage2-done 2000]
"""

import argparse
import json
import shutil
from pathlib import Path

from safetensors.numpy import load_file, save_file


def to_f32(src: Path, dst: Path) -> None:
    tensors = {k: v.astype("float32") for k, v in load_file(str(src)).items()}
    save_file(tensors, str(dst))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--stage2-done", type=int, metavar="STEPS")
    parser.add_argument("--ema-decay", default="0.99", help="as the run's --ema-decay spells it")
    args = parser.parse_args()
    ckpt = args.out / "checkpoint"
    ckpt.mkdir(parents=True, exist_ok=False)
    encoder = args.model / "static_encoder"
    to_f32(encoder / "diffusion_pytorch_model.safetensors", ckpt / "static_encoder.safetensors")
    shutil.copy(encoder / "config.json", ckpt / "static_config.json")
    for name in ("dynamic_encoder", "geometry_decoder", "ego_decoder"):
        to_f32(args.model / f"{name}.safetensors", ckpt / f"{name}.safetensors")
    step = 0
    if args.stage2_done is not None:
        step = args.stage2_done
        average = ckpt / f"ema-{args.ema_decay}"
        average.mkdir()
        for name in ("frame_dit", "trajectory_dit"):
            to_f32(args.model / f"{name}.safetensors", ckpt / f"{name}.safetensors")
            shutil.copy(ckpt / f"{name}.safetensors", average / f"{name}.safetensors")
    (ckpt / "state.json").write_text(json.dumps({"stage": 2, "step": step}))


if __name__ == "__main__":
    main()
