"""Assemble a stage-2-step-0 training checkpoint from a packed model directory.

`unidwm train --out OUT --resume` then trains only stage 2 (the DiTs, from fresh weights) on
the packed model's stage-0 autoencoder and stage-1 encoder and decoders, read back to f32.
Stage 2 rounds its frozen inputs to the shipped dtype, so this computes what the whole recipe's
stage 2 would on those stages 0 and 1.

    python tools/stage2_checkpoint_from_model.py weights/default OUT
"""

import json
import shutil
import sys
from pathlib import Path

from safetensors.numpy import load_file, save_file


def to_f32(src: Path, dst: Path) -> None:
    tensors = {k: v.astype("float32") for k, v in load_file(str(src)).items()}
    save_file(tensors, str(dst))


def main() -> None:
    model, out = Path(sys.argv[1]), Path(sys.argv[2])
    ckpt = out / "checkpoint"
    ckpt.mkdir(parents=True, exist_ok=False)
    encoder = model / "static_encoder"
    to_f32(encoder / "diffusion_pytorch_model.safetensors", ckpt / "static_encoder.safetensors")
    shutil.copy(encoder / "config.json", ckpt / "static_config.json")
    for name in ("dynamic_encoder", "geometry_decoder", "ego_decoder"):
        to_f32(model / f"{name}.safetensors", ckpt / f"{name}.safetensors")
    (ckpt / "state.json").write_text(json.dumps({"stage": 2, "step": 0}))


if __name__ == "__main__":
    main()
