"""bf16 accuracy: `unidwm encode --precision bf16` next to PyTorch's bf16 autocast, both against
the f32 reference, on the committed DINOv3 and DC-AE parity fixtures (same weights, same input).

Errors: max abs error / max |reference| ("rel_max") and 1 - mean per-token cosine similarity
("cos_dist"; tokens are DINOv3's hidden states, DC-AE's per-pixel channel vectors). The bar
(issue 12) is unidwm's error <= 1.5x autocast's. `--write` stores autocast's errors in
tests/fixtures/bf16_autocast_errors.json, which `cargo test --test bf16_accuracy` checks
unidwm against without Python.

  cargo build --release && python tools/check_bf16_accuracy.py [--write]
"""

import argparse
import json
import os
import subprocess
import tempfile

import torch
from safetensors.torch import load_file

from common import FIXTURE_IMAGES, FIXTURES, IMAGES, ROOT

BAR = 1.5


def errors(x: torch.Tensor, ref: torch.Tensor, channel_dim: int) -> dict:
    x, ref = x.double(), ref.double()
    rel_max = ((x - ref).abs().max() / ref.abs().max()).item()
    cos = torch.nn.functional.cosine_similarity(x, ref, dim=channel_dim).mean().item()
    return {"rel_max": rel_max, "cos_dist": 1.0 - cos}


def unidwm_encode(exe, encoder_dir, decode=False, precision="bf16"):
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "out.safetensors")
        cmd = [exe, "encode", "--precision", precision, "--encoder", encoder_dir, "--out", out]
        if decode:
            cmd.append("--decode")
        cmd += [os.path.join(IMAGES, n) for n in FIXTURE_IMAGES]
        subprocess.run(cmd, check=True, capture_output=True, text=True)
        return load_file(out)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--unidwm", default=os.path.join(ROOT, "target", "release", "unidwm"))
    parser.add_argument("--write", action="store_true")
    args = parser.parse_args()
    from diffusers import AutoencoderDC
    from transformers import DINOv3ViTModel

    from make_dcae_fixtures import image_pixels

    checks = {}
    autocast = torch.autocast("cpu", dtype=torch.bfloat16)

    ref = load_file(os.path.join(FIXTURES, "dinov3", "reference.safetensors"))
    for name in ["registers-gelu", "gated-silu"]:
        folder = os.path.join(FIXTURES, "dinov3", name)
        model = DINOv3ViTModel.from_pretrained(folder, attn_implementation="sdpa").eval()
        with torch.inference_mode(), autocast:
            theirs = model(pixel_values=ref["pixel_values"]).last_hidden_state.float()
        ours = unidwm_encode(args.unidwm, folder)["features"]
        expected = ref[f"{name}.last_hidden_state"]
        checks[f"dinov3/{name}"] = {"autocast": errors(theirs, expected, -1), "unidwm": errors(ours, expected, -1)}

    ref = load_file(os.path.join(FIXTURES, "dcae", "reference.safetensors"))
    pixels = image_pixels()
    no_resize = FIXTURE_IMAGES.index("astronaut_224x384.png")
    for name in ["mixed-f16", "conv-interp-f4"]:
        folder = os.path.join(FIXTURES, "dcae", name)
        model = AutoencoderDC.from_pretrained(folder).eval()
        decode = f"{name}.reconstruction" in ref
        with torch.inference_mode(), autocast:
            latent = model.encode(pixels).latent
            rec = model.decode(latent).sample.float() if decode else None
        ours = unidwm_encode(args.unidwm, folder, decode)
        checks[f"dcae/{name}/latent"] = {
            "autocast": errors(latent.float(), ref[f"{name}.latent"], 1),
            "unidwm": errors(ours["latent"], ref[f"{name}.latent"], 1),
        }
        if decode:
            # The reference decodes the f32 latent of the one image that needs no resize.
            expected = ref[f"{name}.reconstruction"]
            one = slice(no_resize, no_resize + 1)
            checks[f"dcae/{name}/reconstruction"] = {
                "autocast": errors(rec[one], expected, 1),
                "unidwm": errors(ours["reconstruction"][one], expected, 1),
            }

    report(checks, "autocast", f"bf16 vs the f32 reference (torch {torch.__version__})",
           "bf16_autocast_errors.json" if args.write else None)


def report(checks, theirs, title, write_to=None) -> None:
    """Prints each check's errors, PyTorch's (key `theirs`) beside unidwm's, against the bar;
    with `write_to`, stores PyTorch's in that fixture file for the Rust test."""
    print(f"{title}; bar: unidwm <= {BAR}x {theirs}")
    ok = True
    for check, e in checks.items():
        for metric in ["rel_max", "cos_dist"]:
            t, u = e[theirs][metric], e["unidwm"][metric]
            ratio = u / t if t > 0 else float("inf")
            ok &= ratio <= BAR
            print(f"  {check:<34} {metric:<8} {theirs} {t:.3e}  unidwm {u:.3e}  ratio {ratio:.2f}"
                  f"{'' if ratio <= BAR else '  FAIL'}")
    print("all within the bar" if ok else "some checks exceed the bar")
    if write_to:
        path = os.path.join(FIXTURES, write_to)
        with open(path, "w") as f:
            json.dump({"torch": torch.__version__, "bar": BAR,
                       "checks": {k: v[theirs] for k, v in checks.items()}}, f, indent=2)
            f.write("\n")
        print(f"wrote {path}")

if __name__ == "__main__":
    main()
