"""How good the bundled model is: an augmented shape classifier, DDIM samples, SDS on free images.

Used by ``meshup-nb bench tiny-model`` and to make the model card's figures.
"""
from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from meshup_nb.guidance import BlendedScoreDistillation, GuidanceConfig
from meshup_nb.lora import sample_images
from meshup_nb.models.tiny import TinyModelConfig
from meshup_nb.models.tiny.shapes import OBJECT_WORDS, all_specs
from meshup_nb.models.tiny.train import generate_dataset

__all__ = ["forward_slice", "ShapeClassifier", "train_classifier", "classify", "ddim_sample", "sds_free_images", "word_renders"]


class ShapeClassifier(nn.Module):
    """A small CNN: (B,3,32,32) in [0,1] -> logits over OBJECT_WORDS."""

    def __init__(self, n_classes: int = len(OBJECT_WORDS)):
        super().__init__()

        def block(i, o):
            return nn.Sequential(nn.Conv2d(i, o, 3, padding=1), nn.BatchNorm2d(o), nn.ReLU(),
                                 nn.Conv2d(o, o, 3, padding=1), nn.BatchNorm2d(o), nn.ReLU(), nn.MaxPool2d(2))

        self.features = nn.Sequential(block(3, 32), block(32, 64), block(64, 128))
        self.head = nn.Sequential(nn.Flatten(), nn.Dropout(0.2), nn.Linear(128 * 16, n_classes))

    def forward(self, x):
        return self.head(self.features(x * 2 - 1))


def _augment(x: torch.Tensor, g: torch.Generator) -> torch.Tensor:
    """Tint, contrast, brightness, noise and flips: SDS and samples are never clean renders, and a
    classifier of clean renders calls every tinted image a cube (measured here: 0.35 vs 0.84 counted good)."""
    B = x.shape[0]
    tint = 1 + 0.25 * (torch.rand(B, 3, 1, 1, generator=g) - 0.5) * 2
    contrast = 0.6 + 0.8 * torch.rand(B, 1, 1, 1, generator=g)
    bright = 0.15 * (torch.rand(B, 1, 1, 1, generator=g) - 0.5) * 2
    mean = x.mean(dim=(1, 2, 3), keepdim=True)
    x = (x - mean) * contrast + mean + bright
    x = x * tint + 0.08 * torch.rand(B, 1, 1, 1, generator=g) * torch.randn(x.shape, generator=g)
    flip = torch.rand(B, generator=g) < 0.5
    x = torch.where(flip[:, None, None, None], x.flip(-1), x)
    return x.clamp(0, 1)


def word_renders(n_meshes_per_spec: int, views: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Fresh renders of every caption's shape, labelled by object word: ((M,3,32,32), (M,))."""
    with tempfile.TemporaryDirectory() as tmp:
        data = generate_dataset(TinyModelConfig(), n_meshes_per_spec, views, seed, Path(tmp))
    specs = all_specs()
    labels = np.array([OBJECT_WORDS.index(specs[s].word) for s in data["spec"]])
    return torch.from_numpy(data["images"]).float() / 255.0, torch.from_numpy(labels)


def train_classifier(images: torch.Tensor, labels: torch.Tensor, steps: int = 1500, seed: int = 0,
                     progress: bool = False) -> ShapeClassifier:
    from tqdm.auto import tqdm

    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    model = ShapeClassifier()
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=2e-3, total_steps=steps)
    model.train()
    for _ in tqdm(range(steps), desc="shape classifier", disable=not progress):
        idx = torch.randint(0, len(images), (64,), generator=g)
        loss = F.cross_entropy(model(_augment(images[idx], g)), labels[idx], label_smoothing=0.05)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    return model.eval()


CLASSIFIER_RESOLUTION = 32


@torch.no_grad()
def classify(model: ShapeClassifier, images: torch.Tensor, batch: int = 256) -> torch.Tensor:
    """(B,) predicted word indices of (B,3,R,R) images in [0,1]; images of another size are resized
    to the classifier's 32 px first (antialiased bilinear: the 64 px second-generation model's)."""
    if images.shape[-1] != CLASSIFIER_RESOLUTION:
        images = F.interpolate(images, size=(CLASSIFIER_RESOLUTION,) * 2, mode="bilinear", align_corners=False,
                               antialias=True)
    return torch.cat([model(images[i:i + batch].clamp(0, 1)).argmax(1) for i in range(0, len(images), batch)])


def ddim_sample(denoiser, prompts: list[str], guidance: float, steps: int = 50, seed: int = 0) -> torch.Tensor:
    """(B,3,R,R) DDIM samples in [0,1] with classifier-free guidance, one per prompt (latent models'
    decoded by their autoencoder)."""
    return sample_images(denoiser, prompts, steps=steps, guidance_scale=guidance,
                         generator=torch.Generator().manual_seed(seed), batch=max(1, len(prompts)))


def sds_free_images(denoiser, start: torch.Tensor, prompts: list[str], guidance: float, steps: int = 300,
                    lr: float = 0.02, seed: int = 0, progress: bool = False) -> torch.Tensor:
    """Optimise free images (B,3,R,R), one prompt each, with SDS from ``start`` (Adam lr 0.02,
    t ~ U(0.02, 0.98) T, w = 1 - alpha_bar)."""
    from tqdm.auto import tqdm

    bsd = BlendedScoreDistillation(denoiser, GuidanceConfig(guidance_scale=guidance))
    logits = torch.logit(start.clamp(0.02, 0.98)).clone().requires_grad_(True)
    opt = torch.optim.Adam([logits], lr=lr * 4)  # lr on logits ~ 4x lr on pixels near 0.5
    g = torch.Generator().manual_seed(seed)
    emb = denoiser.encode(prompts)
    for step in tqdm(range(steps), desc="SDS on images", disable=not progress):
        out = bsd.sds(torch.sigmoid(logits), emb, generator=g, step=step)
        opt.zero_grad()
        out.loss.backward()
        opt.step()
    return torch.sigmoid(logits).detach()


@torch.no_grad()
def forward_slice(denoiser) -> list[float]:
    """A few noise-prediction values at a fixed seed: a fingerprint of weights and architecture.

    The input is noise on the UNet's own grid (pixels, or latents for a latent model); the values
    are 3 neighbouring outputs at the grid's centre row, per channel, for "a cube" and the null prompt.
    """
    g = torch.Generator().manual_seed(0)
    side = denoiser.model_resolution
    x = torch.randn(2, denoiser.unet.config.in_channels, side, side, generator=g)
    eps = denoiser.predict_noise(x, 500, denoiser.encode(["a cube", ""]))
    mid = side // 2
    return [round(v, 4) for v in eps[:, :, mid, mid:mid + 3].flatten().tolist()]

