"""Parity fixtures for the DC-AE static encoder and RGB decoder, from diffusers' AutoencoderDC.

Builds random-weight AutoencoderDC models, perturbs every parameter and randomises the BatchNorm
running statistics (so that they matter), saves them with `save_pretrained` (the layout users
download: config.json + diffusion_pytorch_model.safetensors) and runs `encode(x).latent` and
`decode(latent).sample` on

  * the real fixture images at 224x384: diffusers has no image processor, so the input is
    `pixel_values * 2 - 1`, where `pixel_values` are the transformers-style resized images in
    [0, 1] (DINOv3ViTImageProcessor without normalisation; the same resize unidwm uses);
  * a small random batch (2 x 3 x 16 x 32) on which the deepest stages fall back to diffusers'
    quadratic attention (H * W <= attention_head_dim).

  python tools/make_dcae_fixtures.py               # small committed fixtures (tests/fixtures/dcae)
  python tools/make_dcae_fixtures.py --full        # full dc-ae-f32c32-in-1.0 check into tools/out/
                                                   # (random weights; runs unidwm, prints errors)
"""

import argparse
import json
import os
import subprocess

import diffusers
import torch
from diffusers import AutoencoderDC
from safetensors.torch import load_file, save_file
from transformers import DINOv3ViTImageProcessor

from common import FIXTURE_IMAGES, FIXTURES, IMAGES, ROOT, ensure_fixture_images, load_images, perturb_

SIZE = {"height": 224, "width": 384}
OUT = os.path.join(ROOT, "tools", "out")

R, E = "ResBlock", "EfficientViTBlock"

# Two small configs that between them flip every field that changes the computation.
SMALL_CONFIGS = {
    # Both block types in encoder and decoder, a 0-layer first stage (conv_in / conv_out are
    # pixel (un)shuffle blocks), multiscale qkv with one and two kernel sizes, batch-norm decoder
    # stages (ResBlock and attention), rms_norm, per-stage activations, both shortcuts.
    "mixed-f16": dict(
        in_channels=3, latent_channels=8, attention_head_dim=8,
        encoder_block_types=[R, R, R, E, E],
        decoder_block_types=[R, R, E, R, E],
        encoder_block_out_channels=[8, 16, 16, 32, 32],
        decoder_block_out_channels=[8, 16, 16, 32, 32],
        encoder_layers_per_block=[0, 1, 1, 1, 1],
        decoder_layers_per_block=[0, 1, 1, 2, 1],
        encoder_qkv_multiscales=[[], [], [], [], [3, 5]],
        decoder_qkv_multiscales=[[], [], [3], [], []],
        upsample_block_type="pixel_shuffle", downsample_block_type="pixel_unshuffle",
        decoder_norm_types=["batch_norm", "batch_norm", "batch_norm", "rms_norm", "rms_norm"],
        decoder_act_fns=["relu", "relu", "silu", "gelu", "silu"],
        encoder_out_shortcut=True, decoder_in_shortcut=True, decoder_conv_act_fn="relu",
        scaling_factor=0.41,
    ),
    # Plain conv_in / conv_out (first stage has layers), strided-conv downsampling, nearest
    # interpolation upsampling, no shortcuts, single-string block / norm / activation fields,
    # mish and silu activations, a larger head dimension.
    "conv-interp-f4": dict(
        in_channels=3, latent_channels=4, attention_head_dim=32,
        encoder_block_types=[R, E, E],
        decoder_block_types="ResBlock",
        encoder_block_out_channels=[8, 32, 32],
        decoder_block_out_channels=[8, 16, 32],
        encoder_layers_per_block=[1, 1, 1],
        decoder_layers_per_block=[1, 2, 1],
        encoder_qkv_multiscales=[[], [3], []],
        decoder_qkv_multiscales=[[], [], []],
        upsample_block_type="interpolate", downsample_block_type="conv",
        decoder_norm_types="rms_norm", decoder_act_fns="mish",
        encoder_out_shortcut=False, decoder_in_shortcut=False, decoder_conv_act_fn="silu",
        scaling_factor=1.0,
    ),
}

# mit-han-lab/dc-ae-f32c32-in-1.0-diffusers.
F32C32_IN_1_0 = dict(
    in_channels=3, latent_channels=32, attention_head_dim=32,
    encoder_block_types=[R, R, R, E, E, E],
    decoder_block_types=[R, R, R, E, E, E],
    encoder_block_out_channels=[128, 256, 512, 512, 1024, 1024],
    decoder_block_out_channels=[128, 256, 512, 512, 1024, 1024],
    encoder_layers_per_block=[0, 4, 8, 2, 2, 2],
    decoder_layers_per_block=[0, 5, 10, 2, 2, 2],
    encoder_qkv_multiscales=[[], [], [], [], [], []],
    decoder_qkv_multiscales=[[], [], [], [], [], []],
    upsample_block_type="pixel_shuffle", downsample_block_type="pixel_unshuffle",
    decoder_norm_types=["batch_norm", "batch_norm", "batch_norm", "rms_norm", "rms_norm", "rms_norm"],
    decoder_act_fns=["relu", "relu", "relu", "silu", "silu", "silu"],
    encoder_out_shortcut=True, decoder_in_shortcut=True, decoder_conv_act_fn="relu",
    scaling_factor=0.3189,
)


def randomise_batch_norm_(model: torch.nn.Module, seed: int) -> None:
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for _, m in sorted(model.named_modules(), key=lambda kv: kv[0]):
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.copy_(torch.randn(m.running_mean.shape, generator=gen) * 0.5)
                m.running_var.copy_(torch.rand(m.running_var.shape, generator=gen) * 1.5 + 0.5)


def make_model(cfg: dict, seed: int, out_dir: str, std: float = 0.05) -> AutoencoderDC:
    torch.manual_seed(seed)
    model = AutoencoderDC(**cfg).eval()
    perturb_(model, seed + 1, std=std)
    randomise_batch_norm_(model, seed + 2)
    model.save_pretrained(out_dir)
    return model


def image_pixels() -> torch.Tensor:
    processor = DINOv3ViTImageProcessor(do_normalize=False)
    pixels = processor(images=load_images(), size=SIZE, return_tensors="pt")["pixel_values"]
    return pixels * 2 - 1


def run(model: AutoencoderDC, x: torch.Tensor):
    with torch.inference_mode():
        latent = model.encode(x).latent
        reconstruction = model.decode(latent).sample
    return latent.contiguous(), reconstruction.contiguous()


def small_fixtures() -> None:
    """Keeps the committed file small: the inputs are not stored (unidwm's tests rebuild them
    from the images with the same preprocessing), latents are stored for the three images and
    the 224x384 reconstruction for the image that needs no resize in the first config only;
    the small random batch is stored with all its outputs."""
    root = os.path.join(FIXTURES, "dcae")
    os.makedirs(root, exist_ok=True)
    pixels = image_pixels()
    small = torch.rand(2, 3, 16, 32, generator=torch.Generator().manual_seed(7)) * 2 - 1
    tensors = {"small.pixel_values": small}
    no_resize = FIXTURE_IMAGES.index("astronaut_224x384.png")
    for i, (name, cfg) in enumerate(SMALL_CONFIGS.items()):
        model = make_model(cfg, seed=300 + 10 * i, out_dir=os.path.join(root, name))
        latent, rec = run(model, pixels)
        tensors[f"{name}.latent"] = latent
        if i == 0:
            tensors[f"{name}.reconstruction"] = rec[no_resize : no_resize + 1].contiguous()
        print(f"{name}: latent {tuple(latent.shape)} max |x| {latent.abs().max():.3f}, "
              f"reconstruction {tuple(rec.shape)} max |x| {rec.abs().max():.3f}")
        latent, rec = run(model, small)
        tensors[f"small.{name}.latent"] = latent
        tensors[f"small.{name}.reconstruction"] = rec
        print(f"small.{name}: latent {tuple(latent.shape)} max |x| {latent.abs().max():.3f}, "
              f"reconstruction {tuple(rec.shape)} max |x| {rec.abs().max():.3f}")
    save_file(tensors, os.path.join(root, "reference.safetensors"))
    with open(os.path.join(root, "reference.json"), "w") as f:
        json.dump({"images": FIXTURE_IMAGES, "size": SIZE, "input": "pixel_values * 2 - 1",
                   "reconstruction_image": FIXTURE_IMAGES[no_resize],
                   "configs": list(SMALL_CONFIGS), "diffusers": diffusers.__version__,
                   "torch": torch.__version__}, f, indent=2)


def full_check(unidwm: str) -> None:
    """The full f32c32-in-1.0 config on random weights: diffusers vs `unidwm encode --decode`."""
    model_dir = os.path.join(OUT, "dc-ae-f32c32-in-1.0-random")
    model = make_model(F32C32_IN_1_0, seed=500, out_dir=model_dir)
    latent, rec = run(model, image_pixels())
    out = os.path.join(OUT, "dcae_full_ours.safetensors")
    images = [os.path.join(IMAGES, n) for n in FIXTURE_IMAGES]
    subprocess.run([unidwm, "encode", "--encoder", model_dir, "--decode", "--out", out, *images], check=True)
    ours = load_file(out)
    for name, ref in [("latent", latent), ("reconstruction", rec)]:
        err = (ours[name].double() - ref.double()).abs().max().item()
        scale = ref.abs().max().item()
        print(f"f32c32-in-1.0 {name} {tuple(ref.shape)}: max abs error {err:.3e}, max |x| {scale:.3f}, "
              f"relative {err / scale:.3e}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--full", action="store_true", help="check the full f32c32-in-1.0 config instead")
    parser.add_argument("--unidwm", default=os.path.join(ROOT, "target", "release", "unidwm"))
    args = parser.parse_args()
    ensure_fixture_images()
    if args.full:
        full_check(args.unidwm)
    else:
        small_fixtures()


if __name__ == "__main__":
    main()
