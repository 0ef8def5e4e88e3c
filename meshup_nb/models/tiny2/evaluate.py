"""Measurements of a bundled model that work for pixel and latent Denoisers alike: self-attention
locality on renders of a source mesh, sample consistency (DDIM samples, decoded for latent models) and free-image SDS
scored by today's shape classifier.

``attention_locality`` is issue 18's figure: for control patches on renders of the source mesh the
deformations start from, the mean self-attention a control pixel gives to a pixel of its own patch
over the mean it gives to a pixel of the rest of the object (1.0: attention ignores the patch).
"""
from __future__ import annotations

import math
from contextlib import contextmanager

import numpy as np
import torch
import torch.nn.functional as F

__all__ = [
    "CONTROL_PATCHES",
    "control_masks",
    "record_self_attention",
    "attention_locality",
    "attention_maps",
    "sphere_renders",
    "sds_consistency",
    "sample_consistency",
]

# (axis, threshold): vertices of the unit icosphere with coordinate > threshold. y > 0.7 is the top
# cap of issue 18's localisation measurement (15% of the sphere's area); x > 0.7 is the same cap
# on the side, which the cameras see edge-on as often as face-on.
CONTROL_PATCHES = {"top": (1, 0.7), "side": (0, 0.7)}


@contextmanager
def record_self_attention(unet):
    """Inside the block, every self-attention layer (``attn1``) of ``unet`` records its attention
    rows: yields a dict name -> (B,N,N) float tensor, filled by each forward pass; the layers'
    outputs are unchanged."""
    from meshup_nb.guidance import AttentionRecorder, install_attention

    store: dict[str, torch.Tensor] = {}

    def processor_for(layer):
        if layer.kind != "self":
            return None
        return AttentionRecorder(layer.processor, layer.variant,
                                 lambda probs, n_text, name=layer.name: store.__setitem__(name, probs.mean(1).float()))

    with install_attention(unet, processor_for):
        yield store


def control_masks(n_views: int, resolution: int, camera_config, seed: int = 0, subdivisions: int = 3):
    """Renders of the icosphere(subdivisions) source mesh and its control patches.

    Returns (images (B,3,R,R) in [0,1], object (B,R,R) coverage, patches {name: (B,R,R) coverage}).
    """
    from meshup_nb.mesh import icosphere
    from meshup_nb.render import RenderConfig, rasterize_vertex_field, render, sample_cameras

    mesh = icosphere(subdivisions)
    V = torch.as_tensor(np.asarray(mesh.vertices), dtype=torch.float32)
    Fc = torch.as_tensor(np.asarray(mesh.faces), dtype=torch.long)
    cams = sample_cameras(n_views, V, camera_config, generator=torch.Generator().manual_seed(seed))
    with torch.no_grad():
        images = render(V, Fc, cams, RenderConfig(raster_res=max(128, 2 * resolution), out_res=resolution)).images
        obj = rasterize_vertex_field(torch.ones(len(V)), V, Fc, cams, resolution)
        patches = {name: rasterize_vertex_field((V[:, axis] > thr).float(), V, Fc, cams, resolution)
                   for name, (axis, thr) in CONTROL_PATCHES.items()}
    return images, obj, patches


def _ratio(probs: torch.Tensor, patch: torch.Tensor, obj: torch.Tensor) -> list[float | None]:
    """Per image: mean over control pixels of (mean attention to a patch pixel) / (mean attention
    to a pixel of the rest of the object). probs (B,N,N); patch, obj (B,h,w) coverage. None where
    the patch or the rest holds no pixel at this grid (coverage >= 0.5)."""
    out = []
    for b in range(probs.shape[0]):
        p = patch[b].flatten() >= 0.5
        rest = (obj[b].flatten() >= 0.5) & ~p
        if p.sum() == 0 or rest.sum() == 0:
            out.append(None)
            continue
        rows = probs[b][p]  # (P,N): attention of each control pixel
        own = rows[:, p].mean(1)
        other = rows[:, rest].mean(1)
        out.append(float((own / other.clamp_min(1e-12)).mean()))
    return out


@torch.no_grad()
def attention_locality(denoiser, *, prompts=("a cube", "a cone"), timesteps=(200, 500, 800), n_views: int = 8,
                       seed: int = 0) -> dict:
    """Issue 18's ``attention_locality`` of any Denoiser (pixel or latent).

    Renders the icosphere(3) source from ``n_views`` of the model's own training cameras, noises
    each render at every timestep in ``timesteps`` (seeded), runs the conditional UNet for every
    prompt, and for each self-attention layer and each control patch in CONTROL_PATCHES computes
    the locality ratio (see module docstring) at that layer's grid (patch and object coverage
    area-averaged to it). Ratios are averaged over views, timesteps, prompts and patches.

    Returns dict(attention_locality = best layer's ratio, attention_locality_layer = its name,
    attention_locality_by_layer = {layer: ratio}, attention_locality_by_timestep = {t: best-layer
    ratio}, attention_locality_by_patch = {patch: best-layer ratio}, attention_locality_by_grid =
    {grid side: the best ratio among the layers at that grid}).
    """
    images, obj, patches = control_masks(n_views, denoiser.resolution, denoiser.camera_config(), seed)
    x0 = denoiser.prepare(images)
    g = torch.Generator().manual_seed(seed)
    # per (layer, t, patch): list of per-image ratios
    sums: dict[tuple[str, int, str], list[float]] = {}
    sides: dict[str, int] = {}
    with record_self_attention(denoiser.unet) as store:
        for t in timesteps:
            noise = torch.randn(x0.shape, generator=g).to(x0)
            x_t = denoiser.add_noise(x0, noise, t)
            for prompt in prompts:
                store.clear()
                denoiser.predict_noise(x_t, t, denoiser.encode([prompt]).expand(len(x_t), -1, -1))
                for name, probs in store.items():
                    side = sides[name] = math.isqrt(probs.shape[-1])
                    o = F.interpolate(obj[:, None], size=(side, side), mode="area")[:, 0]
                    for pname, pmask in patches.items():
                        pm = F.interpolate(pmask[:, None], size=(side, side), mode="area")[:, 0]
                        vals = [v for v in _ratio(probs, pm, o) if v is not None]
                        sums.setdefault((name, t, pname), []).extend(vals)
    layers = list(dict.fromkeys(k[0] for k in sums))  # the UNet's order

    def mean(keys):
        """Rounded mean of the ratios under `keys`; None when no view saw the patch there."""
        vals = [v for k in keys for v in sums.get(k, [])]
        return round(float(np.mean(vals)), 4) if vals else None

    by_layer = {name: mean([(name, t, p) for t in timesteps for p in patches]) for name in layers}
    by_layer = {k: v for k, v in by_layer.items() if v is not None}
    if not by_layer:
        raise ValueError("no self-attention layer saw a control patch; render at a higher resolution")
    best = max(by_layer, key=by_layer.get)
    return dict(
        attention_locality=by_layer[best],
        attention_locality_layer=best,
        attention_locality_by_layer=by_layer,
        attention_locality_by_timestep={str(t): mean([(best, t, p) for p in patches]) for t in timesteps},
        attention_locality_by_patch={p: mean([(best, t, p) for t in timesteps]) for p in patches},
        # the best layer can be the coarsest, where a patch is a pixel or two: the best per grid
        # says whether the fine maps the ROI draws on are local too
        attention_locality_by_grid={str(side): max(v for k, v in by_layer.items() if sides[k] == side)
                                    for side in sorted({sides[k] for k in by_layer}, reverse=True)},
    )


@torch.no_grad()
def attention_maps(denoiser, *, prompt: str = "a cube", patch: str = "top", t: int = 500, n_views: int = 4,
                   seed: int = 0) -> dict:
    """Where a control patch's pixels look, layer by layer: the self-attention rows of the patch's
    pixels (coverage >= 0.5 at each layer's grid), averaged, on renders of the icosphere(3) source.

    Returns dict(images (V,3,R,R) renders, patch (V,R,R) coverage, maps {layer: (V,h,w)} mean
    attention of the patch's pixels to each pixel, or None for a view whose patch holds no pixel at
    that grid). The renders and the noise are those of :func:`attention_locality` with ``seed``.
    """
    images, obj, patches = control_masks(n_views, denoiser.resolution, denoiser.camera_config(), seed)
    x0 = denoiser.prepare(images)
    noise = torch.randn(x0.shape, generator=torch.Generator().manual_seed(seed)).to(x0)
    x_t = denoiser.add_noise(x0, noise, t)
    with record_self_attention(denoiser.unet) as store:
        denoiser.predict_noise(x_t, t, denoiser.encode([prompt]).expand(len(x_t), -1, -1))
    maps = {}
    for name, probs in store.items():
        side = math.isqrt(probs.shape[-1])
        pm = F.interpolate(patches[patch][:, None], size=(side, side), mode="area")[:, 0].flatten(1) >= 0.5
        maps[name] = [probs[b][pm[b]].mean(0).view(side, side) if pm[b].any() else None for b in range(len(probs))]
    return dict(images=images, patch=patches[patch], maps=maps)


# ---------------------------------------------------------------------- samples and free-image SDS
def classifier(quick: bool = False):
    """Today's augmented shape classifier (``meshup_nb.models.tiny.evaluate``), trained as bench
    tiny-model trains it, with its held-out accuracy: (model, accuracy)."""
    from meshup_nb.models.tiny.evaluate import classify, train_classifier, word_renders

    train_x, train_y = word_renders(2 if quick else 12, 6, seed=101)
    clf = train_classifier(train_x, train_y, steps=100 if quick else 1500)
    test_x, test_y = word_renders(1 if quick else 4, 6, seed=202)
    return clf, float((classify(clf, test_x) == test_y).float().mean())


def sample_consistency(denoiser, clf, guidance: float, per_word: int = 4, steps: int = 50, seed: int = 0) -> float:
    """Share of DDIM samples of "a WORD" that today's classifier calls WORD."""
    from meshup_nb.models.tiny.evaluate import classify, ddim_sample
    from meshup_nb.models.tiny.shapes import OBJECT_WORDS

    prompts = [f"a {w}" for w in OBJECT_WORDS for _ in range(per_word)]
    labels = torch.tensor([i for i in range(len(OBJECT_WORDS)) for _ in range(per_word)])
    samples = ddim_sample(denoiser, prompts, guidance, steps=steps, seed=seed)
    return float((classify(clf, samples) == labels).float().mean())


def sphere_renders(denoiser, n: int, seed: int) -> torch.Tensor:
    """(n,3,R,R) renders in [0,1] of the shape world's sphere from n of the model's cameras (seeded):
    the starting images of free-image SDS."""
    from meshup_nb.models.tiny.shapes import shape_mesh
    from meshup_nb.render import RenderConfig, render, sample_cameras

    V, Fc = shape_mesh("sphere")
    Vt = torch.tensor(V, dtype=torch.float32)
    cams = sample_cameras(n, Vt, denoiser.camera_config(), generator=torch.Generator().manual_seed(seed))
    with torch.no_grad():
        return render(Vt, torch.tensor(Fc), cams, RenderConfig(raster_res=128, out_res=denoiser.resolution)).images


def sds_consistency(denoiser, clf, per_word: int = 2, steps: int = 300, guidance: float | None = None,
                    seed: int = 5) -> tuple[float, torch.Tensor]:
    """bench tiny-model's free-image SDS: renders of the sphere from the model's cameras, one
    "a WORD" prompt each, optimised with SDS; returns (share the classifier calls WORD, images)."""
    from meshup_nb.models.tiny.evaluate import classify, sds_free_images
    from meshup_nb.models.tiny.shapes import OBJECT_WORDS

    prompts = [f"a {w}" for w in OBJECT_WORDS for _ in range(per_word)]
    labels = torch.tensor([i for i in range(len(OBJECT_WORDS)) for _ in range(per_word)])
    start = sphere_renders(denoiser, len(prompts), seed)
    scale = denoiser.default_guidance_scale if guidance is None else guidance
    images = sds_free_images(denoiser, start, prompts, scale, steps=steps)
    return float((classify(clf, images) == labels).float().mean()), images
