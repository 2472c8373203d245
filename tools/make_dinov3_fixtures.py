"""Parity fixtures for the DINOv3 static encoder, from transformers' DINOv3ViTModel.

Builds random-weight DINOv3 models in the Hugging Face layout (save_pretrained), perturbs every
parameter, runs the transformers image processor and model on real images at 224x384 and saves
the inputs and last_hidden_state.

  python tools/make_dinov3_fixtures.py                 # small committed fixtures (tests/fixtures/dinov3)
  python tools/make_dinov3_fixtures.py --full OUT_DIR [--unidwm target/release/unidwm]
      # full ViT-B/16 config, on demand (not committed); with --unidwm, also runs
      # `unidwm encode` on the same images and prints its max abs error
"""

import argparse
import json
import os

import subprocess

import torch
from safetensors.torch import load_file, save_file
from transformers import DINOv3ViTConfig, DINOv3ViTImageProcessor, DINOv3ViTModel

from common import FIXTURE_IMAGES, FIXTURES, IMAGES, ensure_fixture_images, load_images, max_abs, perturb_

SIZE = {"height": 224, "width": 384}

# Two small configs that between them flip every field that changes the computation.
SMALL_CONFIGS = {
    "registers-gelu": dict(
        hidden_size=96, intermediate_size=256, num_hidden_layers=2, num_attention_heads=4,
        num_register_tokens=4, patch_size=16, hidden_act="gelu", layer_norm_eps=1e-5,
        rope_theta=100.0, query_bias=True, key_bias=False, value_bias=True, proj_bias=True,
        mlp_bias=True, use_gated_mlp=False, layerscale_value=0.5,
    ),
    "gated-silu": dict(
        hidden_size=64, intermediate_size=160, num_hidden_layers=3, num_attention_heads=2,
        num_register_tokens=0, patch_size=32, hidden_act="silu", layer_norm_eps=1e-6,
        rope_theta=10000.0, query_bias=False, key_bias=True, value_bias=False, proj_bias=False,
        mlp_bias=False, use_gated_mlp=True, layerscale_value=1.0,
    ),
}

VIT_B16 = dict(
    hidden_size=768, intermediate_size=3072, num_hidden_layers=12, num_attention_heads=12,
    num_register_tokens=4, patch_size=16, hidden_act="gelu", layer_norm_eps=1e-5, rope_theta=100.0,
    query_bias=True, key_bias=False, value_bias=True, proj_bias=True, mlp_bias=True,
    use_gated_mlp=False, layerscale_value=1.0,
)


def make_model(cfg: dict, seed: int, out_dir: str) -> DINOv3ViTModel:
    torch.manual_seed(seed)
    model = DINOv3ViTModel(DINOv3ViTConfig(image_size=224, **cfg)).eval()
    perturb_(model, seed + 1)
    model.save_pretrained(out_dir)
    return model


def preprocess(images) -> torch.Tensor:
    processor = DINOv3ViTImageProcessor()
    return processor(images=images, size=SIZE, return_tensors="pt")["pixel_values"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--full", metavar="OUT_DIR", help="write the full ViT-B/16 check to OUT_DIR instead")
    parser.add_argument("--unidwm", metavar="BIN", help="with --full: check this unidwm binary against it")
    args = parser.parse_args()

    ensure_fixture_images()
    pixel_values = preprocess(load_images())
    tensors = {"pixel_values": pixel_values.contiguous()}
    if args.full:
        configs, root = {"vitb16": VIT_B16}, args.full
    else:
        configs, root = SMALL_CONFIGS, os.path.join(FIXTURES, "dinov3")
    os.makedirs(root, exist_ok=True)
    for i, (name, cfg) in enumerate(configs.items()):
        model = make_model(cfg, seed=100 + i, out_dir=os.path.join(root, name))
        with torch.inference_mode():
            out = model(pixel_values=pixel_values).last_hidden_state
        tensors[f"{name}.last_hidden_state"] = out.contiguous()
        print(f"{name}: last_hidden_state {tuple(out.shape)}, max |x| {out.abs().max().item():.3f}")
    save_file(tensors, os.path.join(root, "reference.safetensors"))
    with open(os.path.join(root, "reference.json"), "w") as f:
        json.dump({"images": FIXTURE_IMAGES, "size": SIZE, "configs": list(configs)}, f, indent=2)
    if args.full and args.unidwm:
        out = os.path.join(root, "unidwm_features.safetensors")
        images = [os.path.join(IMAGES, n) for n in FIXTURE_IMAGES]
        subprocess.run([args.unidwm, "encode", "--encoder", os.path.join(root, "vitb16"), "--out", out, *images],
                       check=True)
        ours = load_file(out)["features"]
        for name in configs:
            ref = tensors[f"{name}.last_hidden_state"]
            print(f"{name}: unidwm encode vs transformers: max abs error {max_abs(ours, ref):.3e} "
                  f"(max |x| {ref.abs().max().item():.3f})")


if __name__ == "__main__":
    main()
