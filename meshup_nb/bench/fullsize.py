"""`meshup-nb bench fullsize`: the published DeepFloyd IF and Stable Diffusion architectures, with
random weights, through the library's real code paths on the CPU.

No weights can be downloaded here, so the UNets (and SD's VAE) are built from their published
configs (``meshup_nb/bench/configs``, sources in the README there) with random weights, and the
text encoders (T5-XXL, CLIP-L: far too large to build here) are replaced by a random token
embedding of the right width (4096, 768) behind the library's own T5 / CLIP wrappers.

Checks, per model (SD-1.5: 512-px renders, 64x64 latent; IF-I-M: 64-px pixel space):

* ``bsd``: one Deformer step towards two targets from one view;
* ``localised``: one step of a localised two-target run (ROI capture at every self-attention layer,
  masks on every cross-attention layer);
* ``inversion``: one textual-inversion step; ``lora``: one DreamBooth-LoRA step.

Each check asserts: the right shapes at every attention processor call, the original processors
back afterwards, finite non-zero gradients (on J, the token vector, the LoRA weights), and for the
localised step that the captured rows cover every self-attention layer of the config and that the
ROI map is formed at the finest of their grids. ``run`` executes every check in a subprocess of its
own (peak RSS is per process) and reports seconds and peak RSS per check; ``quick`` narrows the
channels (same blocks, layers, heads and grids) for the test suite.
"""
from __future__ import annotations

import json
import math
import resource
import subprocess
import sys
import time
from dataclasses import dataclass
from importlib import resources

import torch

from meshup_nb.backend import IF_PROFILE, SD_PROFILE
from meshup_nb.deform import DeformConfig, Deformer
from meshup_nb.guidance import (
    BlendedScoreDistillation,
    CLIPTextEncoder,
    ControlledAttnProcessor,
    Denoiser,
    T5TextEncoder,
    attention_layers,
)
from meshup_nb.guidance.denoiser import PROMPT_SUFFIX
from meshup_nb.inversion import InversionConfig, TextualInversion
from meshup_nb.lora import LoRAConfig, fit_source_lora, remove_adapters
from meshup_nb.mesh import icosphere
from meshup_nb.render import RenderConfig, render, sample_cameras
from meshup_nb.roi import ROIConfig

CHECKS = ("bsd", "localised", "inversion", "lora")
WORDS = ["<pad>", "</s>", "<unk>", "<s>", "a", "dog", "cat", "sphere", ",", "3d", "rendering"]


@dataclass(frozen=True)
class ModelSpec:
    """A published architecture: config file names (meshup_nb/bench/configs) and its text encoder."""

    unet: str
    scheduler: str
    text: str  # "t5" | "clip"
    text_width: int  # T5-XXL d_model 4096; CLIP ViT-L/14 text hidden size 768
    vae: str | None = None
    guidance_scale: float = 100.0  # IF: paper; SD: 7.5 (its pipeline's default)
    # narrower channels for `quick`: same block types, layers, grids and head counts where possible
    quick_unet: tuple = ()
    quick_vae: tuple = ()


MODELS = {
    "sd-1.5": ModelSpec(
        unet="sd-1.5-unet", vae="sd-1.5-vae", scheduler="sd-1.5-scheduler", text="clip", text_width=768,
        guidance_scale=7.5,
        quick_unet=(("block_out_channels", [32, 64, 128, 128]),),
        quick_vae=(("block_out_channels", [32, 64, 128, 128]),),
    ),
    "if-m": ModelSpec(
        unet="if-i-m-unet", scheduler="if-i-scheduler", text="t5", text_width=4096,
        quick_unet=(("block_out_channels", [32, 64, 96, 128]), ("attention_head_dim", 16),
                    ("cross_attention_dim", 128)),
    ),
    "if-xl": ModelSpec(unet="if-i-xl-unet", scheduler="if-i-scheduler", text="t5", text_width=4096),
}


class CheckError(AssertionError):
    """A full-size check found the library doing the wrong thing on the real shapes."""


def _require(ok: bool, message: str) -> None:
    if not ok:
        raise CheckError(message)


# ---- building ----------------------------------------------------------------------------------
def load_config(name: str) -> dict:
    """A published config (UNet, VAE or scheduler) shipped in meshup_nb/bench/configs, as a dict."""
    path = resources.files("meshup_nb.bench") / "configs" / f"{name}.json"
    if not path.is_file():
        names = sorted(p.name[:-5] for p in (resources.files("meshup_nb.bench") / "configs").iterdir()
                       if p.name.endswith(".json"))
        raise FileNotFoundError(f"no config {name!r} in meshup_nb/bench/configs; available: {names}")
    return json.loads(path.read_text())


def _tokenizer(bos: bool, max_length: int = 77):
    from tokenizers import Tokenizer, models, pre_tokenizers, processors
    from transformers import PreTrainedTokenizerFast

    tok = Tokenizer(models.WordLevel({w: i for i, w in enumerate(WORDS)}, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    single = "<s> $A </s>" if bos else "$A </s>"  # CLIP wraps in BOS/EOS, T5 appends EOS only
    tok.post_processor = processors.TemplateProcessing(single=single, special_tokens=[("<s>", 3), ("</s>", 1)])
    return PreTrainedTokenizerFast(tokenizer_object=tok, pad_token="<pad>", eos_token="</s>", unk_token="<unk>",
                                   bos_token="<s>", model_max_length=max_length)


def random_text_encoder(kind: str, width: int):
    """The library's T5 / CLIP wrapper around a random token embedding of ``width`` (no layers)."""

    if kind == "t5":
        from transformers import T5Config, T5EncoderModel

        config = T5Config(vocab_size=len(WORDS), d_model=width, d_kv=64, d_ff=64, num_layers=0, num_heads=1,
                          pad_token_id=0, eos_token_id=1, decoder_start_token_id=0)
        return T5TextEncoder(T5EncoderModel(config).eval().requires_grad_(False), _tokenizer(bos=False))
    if kind == "clip":
        from transformers import CLIPTextConfig, CLIPTextModel

        config = CLIPTextConfig(vocab_size=len(WORDS), hidden_size=width, intermediate_size=64, num_hidden_layers=0,
                                num_attention_heads=1, max_position_embeddings=77, pad_token_id=0, bos_token_id=3,
                                eos_token_id=1)
        return CLIPTextEncoder(CLIPTextModel(config).eval().requires_grad_(False), _tokenizer(bos=True))
    raise ValueError(f"text encoder kind must be 't5' or 'clip', got {kind!r}")


def unet_config(model: str, quick: bool = False) -> dict:
    spec = MODELS[model]
    return {**load_config(spec.unet), **(dict(spec.quick_unet) if quick else {})}


def build_denoiser(model: str, *, quick: bool = False, dtype: torch.dtype = torch.float32,
                   device: str | torch.device = "cpu", seed: int = 0):
    """A :class:`~meshup_nb.guidance.Denoiser` of a published architecture with random weights."""
    if model not in MODELS:
        raise ValueError(f"unknown model {model!r}; choose one of {sorted(MODELS)}")
    from diffusers import AutoencoderKL, DDPMScheduler, UNet2DConditionModel


    spec = MODELS[model]
    torch.manual_seed(seed)
    with torch.device(device):  # initialise where the model runs (IF-I-XL: 17 GB in fp32 on a CPU)
        unet = UNet2DConditionModel.from_config(unet_config(model, quick)).to(dtype).eval().requires_grad_(False)
        vae = None
        if spec.vae is not None:
            vae_config = {**load_config(spec.vae), **(dict(spec.quick_vae) if quick else {})}
            vae = AutoencoderKL.from_config(vae_config).to(dtype).eval().requires_grad_(False)
    scheduler = DDPMScheduler.from_config(load_config(spec.scheduler))
    text = random_text_encoder(spec.text, spec.text_width)
    text.model.to(device, dtype)
    # as load_denoiser: the UNet's input side, times the VAE's downsampling for latent models
    resolution = unet.config.sample_size * (2 ** (len(vae.config.block_out_channels) - 1) if vae is not None else 1)
    return Denoiser(unet, text, scheduler.alphas_cumprod.float(), resolution=resolution, vae=vae,
                    suffix=PROMPT_SUFFIX, default_guidance_scale=spec.guidance_scale,
                    prediction_type=scheduler.config.prediction_type, device=device, name=model,
                    profile=IF_PROFILE if spec.text == "t5" else SD_PROFILE)  # as load_pretrained picks


def parameter_count(model: str) -> dict:
    """Parameters of a published UNet (and VAE), built on the meta device (no memory)."""
    from diffusers import AutoencoderKL, UNet2DConditionModel

    spec = MODELS[model]
    with torch.device("meta"):
        unet = UNet2DConditionModel.from_config(load_config(spec.unet))
        out = {"unet": sum(p.numel() for p in unet.parameters())}
        if spec.vae is not None:
            out["vae"] = sum(p.numel() for p in AutoencoderKL.from_config(load_config(spec.vae)).parameters())
    return out


# ---- the probe ---------------------------------------------------------------------------------
class ProcessorProbe:
    """Forward hooks on every attention module of a UNet, recording each call:
    (layer, processor object, input shape, output shape)."""

    def __init__(self, unet):

        self.unet = unet
        self.kinds = attention_layers(unet)
        self.calls: list[tuple[str, object, tuple, tuple]] = []
        self._handles = []

    def __enter__(self) -> ProcessorProbe:
        modules = dict(self.unet.named_modules())
        for name in self.kinds:
            def hook(module, args, kwargs, output, name=name):
                hidden = args[0] if args else kwargs["hidden_states"]
                self.calls.append((name, module.processor, tuple(hidden.shape), tuple(output.shape)))
            self._handles.append(modules[name].register_forward_hook(hook, with_kwargs=True))
        return self

    def __exit__(self, *exc) -> None:
        for h in self._handles:
            h.remove()
        self._handles.clear()

    def check(self, rows: set[int], side: int, *, controlled: str | None = None) -> dict:
        """Every layer ran, outputs keep the input shape, batches are ``rows``, token grids are
        downsamplings of ``side``. controlled : None, "blend" (every layer under a
        ControlledAttnProcessor) or "local" (self layers capture, cross layers mask)."""

        seen = {c[0] for c in self.calls}
        _require(seen == set(self.kinds), f"attention layers that never ran: {sorted(set(self.kinds) - seen)}")
        grids = {}
        for name, proc, shape_in, shape_out in self.calls:
            _require(shape_in == shape_out, f"{name}: processor returned {shape_out} for input {shape_in}")
            _require(shape_in[0] in rows, f"{name}: batch {shape_in[0]}, expected one of {sorted(rows)}")
            tokens = shape_in[2] * shape_in[3] if len(shape_in) == 4 else shape_in[1]
            grid = math.isqrt(tokens)
            _require(grid * grid == tokens and side % grid == 0 and (side // grid) & (side // grid - 1) == 0,
                     f"{name}: {tokens} tokens are not a power-of-two downsampling of {side}x{side}")
            grids[name] = grid
            if controlled is None:
                continue
            _require(isinstance(proc, ControlledAttnProcessor),
                     f"{name}: ran under {type(proc).__name__}, not the guidance processor")
            kind = self.kinds[name]
            if controlled == "blend":
                _require(proc.do_blend, f"{name}: the blending branch is not blended here")
            else:
                if kind in ("self", "joint"):
                    _require(proc.do_capture, f"{name} ({kind}): self-attention rows are not captured")
                if kind in ("cross", "joint"):
                    _require(proc.do_mask, f"{name} ({kind}): cross-attention is not masked")
        by_kind: dict[str, set[int]] = {}
        for name, grid in grids.items():
            by_kind.setdefault(self.kinds[name], set()).add(grid)
        return {"calls": len(self.calls), "layers": len(self.kinds),
                "grids": {k: sorted(v, reverse=True) for k, v in sorted(by_kind.items())}}


def _same_processors(before: dict, unet) -> bool:
    after = unet.attn_processors
    return before.keys() == after.keys() and all(before[k] is after[k] for k in before)


def _finite_nonzero(t: torch.Tensor | None, what: str) -> float:
    _require(t is not None, f"{what}: no gradient")
    _require(bool(torch.isfinite(t).all()), f"{what}: non-finite gradient entries")
    norm = float(t.norm())
    _require(norm > 0, f"{what}: the gradient is exactly zero")
    return norm


# ---- the checks --------------------------------------------------------------------------------
def source_mesh(subdivisions: int = 2):

    return icosphere(subdivisions)  # 2: 320 faces, enough to cover the view


class _RecordingGuidance:
    """Stands in for a Deformer's BlendedScoreDistillation and keeps the last GuidanceOutput."""

    def __init__(self, guidance):
        self._guidance, self.last = guidance, None

    def __call__(self, *args, **kwargs):
        self.last = self._guidance(*args, **kwargs)
        return self.last

    def __getattr__(self, name):
        return getattr(self._guidance, name)


def _deformer(den, control=None, **config):

    # one pass of one view per step: the IF/SD default of 2 accumulated passes would update V_R twice
    cfg = DeformConfig(views=1, grad_accum=1, iterations=1, raster_res=den.resolution, **config)
    return Deformer(source_mesh(), ["a dog", "a cat"], [0.5, 0.3], control=control, denoiser=den, config=cfg)


def check_bsd(den) -> dict:
    """One Deformer step towards two targets (weights 0.5 / 0.3) from one view."""
    d = _deformer(den)
    before = den.unet.attn_processors
    with ProcessorProbe(den.unet) as probe:
        record = d.step()
    out = probe.check({4}, den.model_resolution, controlled="blend")  # 2 targets + blend + plain
    _require(_same_processors(before, den.unet), "the attention processors were not restored after the step")
    return {**out, "j_grad_norm": _finite_nonzero(d.J.grad, "J"), "t": record["t"]}


def check_localised(den) -> dict:
    """One step of a localised two-target run: capture at every self-attention layer, masks on
    every cross-attention layer, the captured rows splatted into the ROI map."""

    d = _deformer(den, control={0: list(range(0, 162, 4))}, roi=ROIConfig(warmup=0.0))
    # seed V_R with one map so that this very step already masks the cross-attention
    V = torch.as_tensor(d.vertices)
    side = den.model_resolution
    d.roi.add(0, torch.rand(1, side, side, generator=torch.Generator().manual_seed(1)), V, d.faces,
              sample_cameras(1, V, generator=torch.Generator().manual_seed(2)))
    d.guidance = _RecordingGuidance(d.guidance)
    added = []
    add = d.roi.add
    d.roi.add = lambda c, maps, *a: (added.append(tuple(maps.shape)), add(c, maps, *a))[-1]
    before = den.unet.attn_processors
    with ProcessorProbe(den.unet) as probe:
        record = d.step()
    del d.roi.add
    out = probe.check({4}, side, controlled="local")
    _require(record["masked"], "the step ran without cross-attention masks")
    _require(_same_processors(before, den.unet), "the attention processors were not restored after the step")
    rows = d.guidance.last.attention_rows or {}
    self_layers = {n for n, k in attention_layers(den.unet).items() if k in ("self", "joint")}
    _require(set(rows) == self_layers, f"ROI rows miss self-attention layers {sorted(self_layers - set(rows))}")
    grids = sorted({r.shape[-1] for r in rows.values()}, reverse=True)
    for name, r in rows.items():
        _require(r.ndim == 4 and r.shape[:2] == (1, len(d.concepts[0].control)) and r.shape[-2] == r.shape[-1],
                 f"{name}: captured rows have shape {tuple(r.shape)}")
        _require(bool(torch.isfinite(r).all()), f"{name}: non-finite attention rows")
    _require(len(added) == 1, f"the ROI map was updated {len(added)} times in one step")
    _require(added[0][-1] >= grids[0], f"the ROI map was formed at {added[0][-1]}x{added[0][-1]}, discarding the "
                                       f"finest captured grid {grids[0]}x{grids[0]}")
    return {**out, "roi_grids": grids, "roi_map": list(added[0]), "j_grad_norm": _finite_nonzero(d.J.grad, "J")}


def _renders(den, n: int = 1):

    mesh = source_mesh()
    V, F = torch.as_tensor(mesh.vertices, dtype=torch.float32), torch.as_tensor(mesh.faces)
    cams = sample_cameras(n, V, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        return render(V, F, cams, RenderConfig(raster_res=den.resolution, out_res=den.resolution)).images


def check_inversion(den) -> dict:
    """One textual-inversion step on one render."""

    before = den.unet.attn_processors
    inv = TextualInversion(den, _renders(den), config=InversionConfig(steps=1, batch_size=1))
    with ProcessorProbe(den.unet) as probe:
        loss = inv.step()
    out = probe.check({1}, den.model_resolution)
    _require(math.isfinite(loss), f"inversion loss {loss}")
    grad = _finite_nonzero(inv.vector.grad, "token vector")
    _require(_same_processors(before, den.unet), "the attention processors changed")
    emb = inv.finish()
    _require(emb.vector.shape == (den.text_encoder.embedding.embedding_dim,), f"vector shape {tuple(emb.vector.shape)}")
    return {**out, "loss": loss, "vector_grad_norm": grad}


def check_lora(den) -> dict:
    """One DreamBooth-LoRA step on one render of the source; the UNet comes back unchanged."""
    from peft.tuners.tuners_utils import BaseTunerLayer


    before = den.unet.attn_processors
    n_params = sum(p.numel() for p in den.unet.parameters())
    with ProcessorProbe(den.unet) as probe:
        adapter = fit_source_lora(den, source_mesh(), config=LoRAConfig.source(iterations=1, views=1), progress=False)
    out = probe.check({1}, den.model_resolution)
    _require(len(adapter.losses) == 1 and math.isfinite(adapter.losses[0]), f"LoRA losses {adapter.losses}")
    lora_b = [v for k, v in adapter.weights.items() if "lora_B" in k]
    _require(bool(lora_b) and all(bool(torch.isfinite(v).all()) for v in adapter.weights.values()),
             "LoRA weights missing or non-finite")
    # peft starts B at zero: one optimiser step must have moved it
    moved = sum(float(v.abs().sum()) for v in lora_b)
    _require(moved > 0, "the LoRA step did not change the adapter (no gradient reached lora_B)")
    remove_adapters(den)
    _require(not any(isinstance(m, BaseTunerLayer) for m in den.unet.modules()), "peft layers left in the UNet")
    _require(sum(p.numel() for p in den.unet.parameters()) == n_params, "the UNet's parameters changed")
    _require(_same_processors(before, den.unet), "the attention processors changed")
    return {**out, "loss": adapter.losses[0], "targets": list(adapter.target_modules), "lora_b_abs_sum": moved}


# ---- activation memory (docs/GPU.md) --------------------------------------------------------------
def measure_activations(model: str, images: int, localised: bool, quick: bool = False, sliced: bool = False) -> dict:
    """Peak RSS growth (MB) of one BSD guidance pass (2 targets + blend + plain, no_grad) over
    ``images`` views, fp32 on the CPU, in this process: the UNet's activation memory at 4*images rows.
    localised : masks on target 0 and 32 captured pixels, so every layer computes its probabilities.
    sliced : attention slicing as ``load_denoiser(attention_slicing=True)`` sets it."""

    den = build_denoiser(model, quick=quick)
    if sliced:
        den.unet.set_attention_slice("auto")
        den.attention_slice = "auto"
    side = den.model_resolution
    g = torch.Generator().manual_seed(0)
    x_t = torch.randn(images, den.unet.config.in_channels, side, side, generator=g)
    targets = [den.encode(["a dog"]), den.encode(["a cat"])]
    kwargs = {}
    if localised:
        kwargs = dict(masks=[(torch.rand(images, side, side, generator=g) > 0.5).float(), None],
                      capture_pixels=torch.randint(0, side * side, (images, 32), generator=g))
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with torch.no_grad():
        BlendedScoreDistillation(den).predict(x_t, 500, targets, [0.5, 0.3], **kwargs)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {"rows": 4 * images, "activation_mb": round((peak - base) / 1024)}


def _child(args: list[str]) -> dict:
    if args[0] == "activations":
        return measure_activations(args[1], int(args[2]), args[3] == "1", args[4] == "1", args[5] == "1")
    return run_check(args[0], args[1], args[2] == "1")


def _in_subprocess(*args: str) -> dict:
    proc = subprocess.run([sys.executable, "-c", "from meshup_nb.bench.fullsize import _child_main; _child_main()",
                           *args], capture_output=True, text=True)
    if proc.returncode != 0:
        tail = proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else f"exit {proc.returncode}"
        return {"ok": False, "error": tail}
    return {"ok": True, **json.loads(proc.stdout.strip().splitlines()[-1])}


def memory_estimate(quick: bool = False) -> dict:
    """IF-I-XL activation memory at the paper's 16 views, scaled from IF-I-M measured on the CPU.

    IF-I-M and IF-I-XL have the same blocks, grids, head width (64) and text length; every
    activation (feature maps ~ channels, attention probabilities ~ heads = channels / 64) grows
    with the channel width, so IF-I-XL's per-row activation is IF-I-M's times 704 / 192 (its
    block_out_channels[0] ratio); fp16 halves it. The per-row figure is the slope between two
    measured batch sizes (subprocesses: peak RSS is per process)."""
    model, sizes = "if-m", (1, 3)
    width = unet_config("if-xl")["block_out_channels"][0] / unet_config(model, quick)["block_out_channels"][0]
    out = {"measured_on": model + (" (narrowed: quick, not a figure)" if quick else ""), "width_ratio": round(width, 4)}
    for name, localised, sliced in (("blend", False, False), ("localised", True, False),
                                    ("localised_sliced", True, True)):
        runs = [_in_subprocess("activations", model, str(n), *("1" if f else "0" for f in (localised, quick, sliced)))
                for n in sizes]
        if not all(r["ok"] for r in runs):
            out[name] = {"error": [r.get("error") for r in runs]}
            continue
        (r0, a0), (r1, a1) = [(r["rows"], r["activation_mb"]) for r in runs]
        per_row_mb = (a1 - a0) / (r1 - r0)
        xl_row_mb = per_row_mb * width / 2  # fp16
        out[name] = {
            "measured": [{"rows": r["rows"], "activation_mb": r["activation_mb"]} for r in runs],
            "if_m_fp32_mb_per_row": round(per_row_mb, 1),
            "if_xl_fp16_mb_per_row": round(xl_row_mb, 1),
            # 16 views x (2 targets + blend + plain) rows in one call; max_batch 16: 16 rows a call
            "if_xl_fp16_gb_16_views": round(64 * xl_row_mb / 1024, 2),
            "if_xl_fp16_gb_max_batch_16": round(16 * xl_row_mb / 1024, 2),
        }
    return out


CHECK_FUNCTIONS = {"bsd": check_bsd, "localised": check_localised, "inversion": check_inversion, "lora": check_lora}


def run_check(model: str, check: str, quick: bool = False) -> dict:
    """Build the model and run one check in this process: {seconds, build_s, peak_rss_mb, ...}."""
    t0 = time.perf_counter()
    den = build_denoiser(model, quick=quick)
    t1 = time.perf_counter()
    result = CHECK_FUNCTIONS[check](den)
    t2 = time.perf_counter()
    rss_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # kB on Linux
    return {"build_s": round(t1 - t0, 2), "seconds": round(t2 - t1, 2), "peak_rss_mb": round(rss_kb / 1024), **result}


def _child_main() -> None:
    print(json.dumps(_child(sys.argv[1:])))


def run(quick: bool = False) -> dict:
    """Every check of every model, each in its own subprocess (for its own peak RSS), then the
    IF-I-XL memory estimate."""
    out: dict = {"quick": quick, "params": {m: parameter_count(m) for m in MODELS}}
    for model in ("sd-1.5", "if-m"):
        for check in CHECKS:
            out[f"{model}.{check}"] = _in_subprocess(model, check, "1" if quick else "0")
    out["all_ok"] = all(v["ok"] for k, v in out.items() if isinstance(v, dict) and "ok" in v)
    out["memory"] = memory_estimate(quick)
    return out
