"""int8 accuracy: `unidwm encode --precision int8` next to PyTorch's dynamic int8 quantisation
(`torch.ao.quantization.quantize_dynamic` of every `nn.Linear`, the x86 default: fbgemm,
weights per tensor, activations per tensor at 7 bits), both against the f32 reference, on the
committed DINOv3 parity fixtures (same weights, same input). DC-AE's linear layers are few
(its attention's projections) and are reported too.

Errors as in check_bf16_accuracy.py ("rel_max", "cos_dist"). The bar (issue 37, "set as the
bf16 one is"): unidwm's error <= 1.5x PyTorch's. `--write` stores PyTorch's errors in
tests/fixtures/int8_dynamic_errors.json, which `cargo test --test int8_accuracy` checks
unidwm against without Python.

  cargo build --release && python tools/check_int8_accuracy.py [--write]
"""

import argparse
import os

import torch
from safetensors.torch import load_file

from check_bf16_accuracy import errors, report, unidwm_encode
from common import FIXTURES, ROOT


def quantized(model):
    torch.backends.quantized.engine = "x86" if "x86" in torch.backends.quantized.supported_engines else "fbgemm"
    return torch.ao.quantization.quantize_dynamic(model, {torch.nn.Linear}, dtype=torch.qint8)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--unidwm", default=os.path.join(ROOT, "target", "release", "unidwm"))
    parser.add_argument("--write", action="store_true")
    args = parser.parse_args()
    from diffusers import AutoencoderDC
    from transformers import DINOv3ViTModel

    from make_dcae_fixtures import image_pixels

    checks = {}
    ref = load_file(os.path.join(FIXTURES, "dinov3", "reference.safetensors"))
    for name in ["registers-gelu", "gated-silu"]:
        folder = os.path.join(FIXTURES, "dinov3", name)
        model = quantized(DINOv3ViTModel.from_pretrained(folder, attn_implementation="sdpa").eval())
        with torch.inference_mode():
            theirs = model(pixel_values=ref["pixel_values"]).last_hidden_state.float()
        ours = unidwm_encode(args.unidwm, folder, precision="int8")["features"]
        expected = ref[f"{name}.last_hidden_state"]
        checks[f"dinov3/{name}"] = {"torch": errors(theirs, expected, -1), "unidwm": errors(ours, expected, -1)}

    ref = load_file(os.path.join(FIXTURES, "dcae", "reference.safetensors"))
    pixels = image_pixels()
    for name in ["mixed-f16", "conv-interp-f4"]:
        folder = os.path.join(FIXTURES, "dcae", name)
        model = quantized(AutoencoderDC.from_pretrained(folder).eval())
        with torch.inference_mode():
            latent = model.encode(pixels).latent
        ours = unidwm_encode(args.unidwm, folder, precision="int8")
        checks[f"dcae/{name}/latent"] = {
            "torch": errors(latent.float(), ref[f"{name}.latent"], 1),
            "unidwm": errors(ours["latent"], ref[f"{name}.latent"], 1),
        }

    report(checks, "torch", f"int8 vs the f32 reference (torch {torch.__version__}, quantize_dynamic)",
           "int8_dynamic_errors.json" if args.write else None)

if __name__ == "__main__":
    main()
