"""Shared helpers for the fixture and benchmark scripts."""

import os
import shutil

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FIXTURES = os.path.join(ROOT, "tests", "fixtures")
IMAGES = os.path.join(FIXTURES, "images")
# Real photographs from scikit-image's bundled data (public domain / CC0, see images/README.md),
# chosen to cover PNG and JPEG, down-scaling by non-integer factors and an image already at
# 224x384 (no resize).
FIXTURE_IMAGES = ["coffee.png", "rocket.jpg", "astronaut_224x384.png"]


def perturb_(model: torch.nn.Module, seed: int, std: float = 0.05) -> None:
    """Adds Gaussian noise to every parameter, so that a dropped bias, a unit norm weight or a
    wrong layer scale changes the outputs."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for _, p in sorted(model.named_parameters()):
            p.add_(torch.randn(p.shape, generator=gen, dtype=p.dtype) * std)


def ensure_fixture_images() -> None:
    """Copies the fixture images from scikit-image's data folder (once)."""
    import skimage
    from PIL import Image

    os.makedirs(IMAGES, exist_ok=True)
    data = os.path.join(os.path.dirname(skimage.__file__), "data")
    for name in ["coffee.png", "rocket.jpg"]:
        dst = os.path.join(IMAGES, name)
        if not os.path.exists(dst):
            shutil.copy(os.path.join(data, name), dst)
    crop = os.path.join(IMAGES, "astronaut_224x384.png")
    if not os.path.exists(crop):
        Image.open(os.path.join(data, "astronaut.png")).convert("RGB").crop((64, 20, 448, 244)).save(crop)


def load_images(names=FIXTURE_IMAGES):
    from PIL import Image

    return [Image.open(os.path.join(IMAGES, n)).convert("RGB") for n in names]


def max_abs(a: torch.Tensor, b: torch.Tensor) -> float:
    return (a.double() - b.double()).abs().max().item()


def round_ratios(torch_rounds: dict, ours: list) -> list:
    """Each of our times over PyTorch's fastest setting in the same round (the host's load
    drifts by 2-4x over minutes, so a ratio is only taken within its round)."""
    return [t / min(times[i] for times in torch_rounds.values()) for i, t in enumerate(ours)]
