"""`meshup-nb bench gpu`: step time and peak GPU memory of the published UNets, random weights, fp16.

Needs a CUDA build of torch and a GPU; nvdiffrast is optional. Without CUDA it says so in one line
and returns ``{"cuda": false}``. It builds IF-I-XL and SD-1.5 from the configs in
meshup_nb/bench/configs (random weights, fp16, a random token embedding in place of T5-XXL /
CLIP, so the text encoder's own memory is *not* in the figures: T5-XXL is 4.8B parameters, 9.5 GB
in fp16, and is needed only until the prompts are encoded) and reports, at 16 views (paper):

* s/step and peak memory of full Deformer steps (solve, render, guidance, backward, Adam) for one
  target, two targets and two localised targets; then the same with ``max_batch`` = 16;
* the pure-torch rasteriser against nvdiffrast (when importable): time and image difference on the
  same cameras;
* the Poisson solve with J on the GPU: where the result lives and what the copies cost.

A setting that runs out of memory is reported as ``{"oom": true}`` and the rest go on.
"""
from __future__ import annotations

import time

import torch

from meshup_nb.bench.fullsize import build_denoiser, parameter_count, source_mesh
from meshup_nb.deform import DeformConfig, Deformer
from meshup_nb.guidance import GuidanceConfig
from meshup_nb.render import RenderConfig, render, sample_cameras
from meshup_nb.roi import ROIConfig
from meshup_nb.solver import PoissonSolver

VIEWS = 16  # paper: 16 views per iteration
STEPS = 3  # timed steps per setting, after one warm-up step
MAX_BATCH = 16  # images per UNet call in the max_batch settings: one branch of 16 views
DEVICE = "cuda"


def _sync() -> None:
    torch.cuda.synchronize()


def _timed(fn, steps: int) -> dict:
    """Warm up once, then time ``steps`` calls; peak memory over the timed calls."""
    fn()
    _sync()
    torch.cuda.reset_peak_memory_stats()
    t0 = time.perf_counter()
    for _ in range(steps):
        fn()
    _sync()
    return {"s_per_step": round((time.perf_counter() - t0) / steps, 3),
            "peak_gb": round(torch.cuda.max_memory_allocated() / 2**30, 2)}


def _setting(den, concepts, weights, *, localised: bool, max_batch: int | None, steps: int) -> dict:

    config = DeformConfig(views=VIEWS, iterations=10**6, roi=ROIConfig(warmup=0.0),
                          guidance=GuidanceConfig(max_batch=max_batch))
    control = {0: list(range(0, 642, 8))} if localised else None  # icosphere(3): 642 vertices
    d = Deformer(source_mesh(3), concepts, weights, control=control, denoiser=den, config=config, device=DEVICE)
    if localised:  # seed V_R so that every timed step masks the cross-attention, as after the warm-up
        V = torch.as_tensor(d.vertices, device=DEVICE)
        side = den.model_resolution
        d.roi.add(0, torch.rand(1, side, side, device=DEVICE), V, d.faces,
                  sample_cameras(1, V.cpu(), generator=torch.Generator().manual_seed(2)).to(DEVICE))
    try:
        return _timed(d.step, steps)
    except torch.cuda.OutOfMemoryError:
        return {"oom": True, "peak_gb": round(torch.cuda.max_memory_allocated() / 2**30, 2)}
    finally:
        del d
        torch.cuda.empty_cache()


def _guidance(model: str, steps: int) -> dict:

    torch.cuda.reset_peak_memory_stats()
    den = build_denoiser(model, dtype=torch.float16, device=DEVICE)
    out = {"params": parameter_count(model), "weights_gb": round(torch.cuda.memory_allocated() / 2**30, 2)}
    settings = {"1_target": (["a dog"], [1.0], False), "2_targets": (["a dog", "a cat"], [0.5, 0.5], False),
                "2_localised": (["a dog", "a cat"], [0.5, 0.5], True)}
    for max_batch in (None, MAX_BATCH):
        for name, (concepts, weights, localised) in settings.items():
            key = name if max_batch is None else f"{name}.max_batch_{max_batch}"
            try:
                out[key] = _setting(den, concepts, weights, localised=localised, max_batch=max_batch, steps=steps)
            except Exception as exc:  # report and go on: one broken setting must not hide the others
                out[key] = {"error": f"{type(exc).__name__}: {exc}"[:300]}
    del den
    torch.cuda.empty_cache()
    return out


def _renderers(steps: int) -> dict:

    mesh = source_mesh(5)  # 20480 faces: the paper's meshes have 10k-30k
    V = torch.as_tensor(mesh.vertices, dtype=torch.float32, device=DEVICE).requires_grad_(True)
    F = torch.as_tensor(mesh.faces, device=DEVICE)
    cams = sample_cameras(VIEWS, V.detach().cpu(), generator=torch.Generator().manual_seed(0)).to(DEVICE)
    out, images = {"faces": int(F.shape[0]), "views": VIEWS}, {}
    for backend in ("torch", "nvdiffrast"):
        config = RenderConfig(raster_res=512, out_res=64, backend=backend)  # paper: 512 px raster, 64 px out

        def step(config=config):
            img = render(V, F, cams, config).images
            img.sum().backward()
            return img

        try:
            images[backend] = step().detach()
            out[backend] = _timed(step, steps)
        except Exception as exc:  # nvdiffrast missing or failing: say so
            out[backend] = {"error": f"{type(exc).__name__}: {exc}"[:300]}
    if len(images) == 2:
        diff = (images["torch"] - images["nvdiffrast"]).abs()
        out["image_diff"] = {"max": round(float(diff.max()), 4), "mean": round(float(diff.mean()), 5)}
    return out


def _poisson(steps: int) -> dict:

    mesh = source_mesh(5)
    solver = PoissonSolver(mesh.vertices, mesh.faces)
    J = solver.identity_jacobians(device=DEVICE).requires_grad_(True)

    def solve():
        solver.solve(J).sum().backward()

    V = solver.solve(J)
    # the factorisation is scipy / CHOLMOD on the CPU: J goes to the CPU and V comes back
    out = {"faces": mesh.n_faces, "factor_on": f"cpu ({solver.backend})", "result_device": str(V.device),
           "solve_fwd_bwd": _timed(solve, steps)}
    Jc = J.detach().cpu().requires_grad_(True)
    out["solve_fwd_bwd_cpu_tensors"] = {"s_per_step": _cpu_time(lambda: solver.solve(Jc).sum().backward(), steps)}
    out["copy_s"] = _timed(lambda: (J.detach().cpu(), V.detach().cpu().to(DEVICE)), steps)["s_per_step"]
    return out


def _cpu_time(fn, steps: int) -> float:
    fn()
    t0 = time.perf_counter()
    for _ in range(steps):
        fn()
    return round((time.perf_counter() - t0) / steps, 4)


def run(quick: bool = False) -> dict:
    if not torch.cuda.is_available():
        print("no CUDA device: `meshup-nb bench gpu` needs a CUDA build of torch and a GPU; nothing was measured")
        return {"cuda": False}
    steps = 1 if quick else STEPS
    out = {"cuda": True, "device": torch.cuda.get_device_name(), "torch": torch.__version__, "views": VIEWS,
           "dtype": "float16", "text_encoder_in_figures": False}
    t0 = time.perf_counter()
    for model in ("if-xl", "sd-1.5"):
        out[model] = _guidance(model, steps)
    out["render"] = _renderers(steps)
    out["poisson"] = _poisson(steps)
    out["seconds"] = round(time.perf_counter() - t0, 1)
    return out
