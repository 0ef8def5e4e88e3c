"""DeformConfig: the settings of one MeshUp run as one tree of frozen sections, and the
denoiser-dependent defaults that fill its ``None`` fields."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal

from meshup_nb.blendfield import FieldConfig
from meshup_nb.config import ConfigError, apply_paths, check_fields, from_dict, get_path, ranged, replace_path, to_dict
from meshup_nb.guidance import Denoiser, GuidanceConfig
from meshup_nb.render import CameraConfig, RenderConfig
from meshup_nb.roi import ROIConfig

__all__ = ["DeformConfig", "LEGACY_PATHS", "apply_settings", "denoiser_defaults", "resolve_config"]


# Keys of the flat DeformConfig before its sections existed, and where each lives now: old
# checkpoints, config.json files, keyframe manifests and `--set KEY=VALUE` commands keep working.
LEGACY_PATHS = {
    "guidance_scale": "guidance.guidance_scale",
    "cfg": "guidance.cfg",
    "roi_proximity": "roi.proximity",
    "roi_warmup": "roi.warmup",
    "inverse_mask_weight": "roi.inverse_mask_weight",
    "final_masked_solve": "roi.final_masked_solve",
    "masked_solve_outside": "roi.masked_solve_outside",
    "raster_res": "render.raster_res",
}
LEGACY_DROPPED = ("snapshot_every",)  # settings that no longer exist (nothing read them)


def _is_legacy(key: str) -> bool:
    """Whether ``key`` is a setting of the flat config of before the sections (_legacy_items reads it)."""
    return key in LEGACY_PATHS or key in LEGACY_DROPPED or key == "t_range"


def _deform_guidance() -> GuidanceConfig:
    # "auto": modified CFG for one target below weight 1 (self-blending), standard otherwise (this
    # project's rule, guidance.bsd.resolve_cfg); "modified" for a whole self-blending sweep, weight 1
    # included, as the paper's ablation (its Fig. "Modifying the classifier-free guidance", 0% to 100%)
    return GuidanceConfig(cfg="auto")


def _deform_render() -> RenderConfig:
    # out_res None: the denoiser's input side, filled in by resolve_config
    return RenderConfig(raster_res=128, out_res=None)  # raster 128 measured here; the paper rasterises at 512


@dataclass(frozen=True)
class DeformConfig:
    """Settings of one MeshUp run, as one tree of frozen sections (``dataclasses.replace`` or
    ``config.replace_path(cfg, "guidance.max_batch", 4)`` to change). ``None`` means "the
    denoiser's default" (see denoiser_defaults).

    Sections: ``guidance`` (SDS/BSD: guidance scale, CFG mode, timesteps and annealing, weighting,
    layers, max_batch; guidance.bsd.GuidanceConfig), ``roi`` (localisation; roi.ROIConfig),
    ``render`` (the renderer: raster_res, out_res, shading, backend; render.RenderConfig), ``camera``
    and ``late_camera`` (view distributions; render.CameraConfig), ``field`` (one J at fixed weights,
    or a blend field J(w) over the simplex; blendfield.FieldConfig).

    ``raster_res=`` (and ``raster_res`` to read) is the old name of ``render.raster_res``: given,
    it sets it."""

    iterations: int | None = ranged(None, ge=1)  # IF: 2400 (paper); tiny: measured, see denoiser_defaults
    lr: float | None = ranged(None, gt=0)  # Adam on J; None: the denoiser's default (official code 0.0025)
    views: int = ranged(8, ge=1)  # renders per forward pass: official code (paper: 16 per step, see grad_accum)
    # passes of `views` renders whose gradients one Adam step sums (each with its own cameras, t and
    # noise); None: the denoiser's default (IF/SD 2: 8 x 2 = the paper's 16 renders per step, as the
    # official code's 2 accumulated steps; bundled model 1: its measured defaults)
    grad_accum: int | None = ranged(None, ge=1)
    # x mean((J-I)^2); IF: 500 = official 50000 / 100 (its SDS weight). Self-blending weights set how far
    # the mesh goes only where this binds (Adam evens out the step size): raise it to interpolate
    # (bench concepts: MESH_REG_WEIGHT on the bundled model)
    reg_weight: float | None = ranged(None, ge=0)
    # "squared_mean": reg_weight x mean_i ||J_i - I||_F^2 (official code). "face_l2": reg_weight x
    # sum_i ||J_i - I||_F (paper, L_I), whose gradient has the same size at every face that moved,
    # however little; the paper gives no alpha for it (equal pull to squared_mean's at a per-face
    # deviation d: reg_weight_l2 = 2 d reg_weight_sq / (9 F)). Measured here, bundled model, icosphere
    # (1280 faces) -> "a cube", 150 steps, seed 0: squared_mean 500: mean displacement 0.1202, rel.
    # Chamfer 1.011; face_l2 0.0174 (= the formula at d 0.2): 0.1159, 1.0087; face_l2 0.39 (= 500 / F):
    # 0.0006, 1.001 (frozen). Equal pull, equal result: the squared mean stays the default
    reg_norm: Literal["squared_mean", "face_l2"] = "squared_mean"
    guidance: GuidanceConfig = field(default_factory=_deform_guidance)  # defaults: see GuidanceConfig
    roi: ROIConfig = field(default_factory=ROIConfig)  # defaults: see ROIConfig
    # out_res None: the denoiser's resolution; a raster_res below out_res is raised to it (resolve_config)
    render: RenderConfig = field(default_factory=_deform_render)
    camera: CameraConfig | None = None  # None: the denoiser's training distribution / official ranges
    # A view curriculum: from `late_camera_from` x iterations on, views come from `late_camera`.
    # None: the denoiser's default (tiny-v1: views from above after the first third, see
    # denoiser_defaults; tiny2 and IF/SD: no switch). An explicit `camera` alone also means no switch.
    late_camera: CameraConfig | None = None
    late_camera_from: float | None = ranged(None, ge=0, le=1)  # a fraction of the iterations (1: no switch)
    checkpoint_every: int = ranged(50, ge=1)  # steps between checkpoints (with a checkpoint path): here, a Ctrl-C loses <= 50
    # drives cameras, timesteps and noise: here, any fixed value in torch.Generator.manual_seed's range
    seed: int = ranged(0, ge=0, le=2**64 - 1)
    # what the run optimises: one J at fixed weights (degree 0), or a blend field J(w); see FieldConfig
    field: FieldConfig = dataclasses.field(default_factory=FieldConfig)

    def __post_init__(self) -> None:
        check_fields(self)  # types, finiteness and every field's ranged() bounds

    def to_dict(self) -> dict:
        return to_dict(self)

    @classmethod
    def from_dict(cls, data: dict) -> DeformConfig:
        """Rebuild from ``to_dict``'s output; the flat dicts written before the sections existed
        (checkpoints, config.json, keyframe manifests) are read too (LEGACY_PATHS)."""
        data = dict(data)
        # every to_dict writes every field: a dict without these was written before they existed,
        # and keeps the behaviour of then (one pass of views per step, one t per step)
        data.setdefault("grad_accum", 1)
        if isinstance(data.get("guidance", {}), dict):
            data["guidance"] = {"timesteps": "per_step", **data.get("guidance", {})}
        legacy = [(key, data.pop(key)) for key in list(data) if _is_legacy(key)]
        config = from_dict(cls, data)
        for key, value in legacy:
            config = cls.apply_legacy(config, key, value)
        return config

    @staticmethod
    def apply_legacy(config: DeformConfig, key: str, value) -> DeformConfig:
        """``config`` with one setting of the old flat config applied at its new place (None: the
        default, kept)."""
        return apply_paths(config, _legacy_items(key, value))


def _with_old_raster_res(init):
    # the keyword of before the render section: not a field, so to_dict writes render.raster_res
    # alone and dataclasses.replace never passes it again over a new render section
    def __init__(self, *args, raster_res: int | None = None, **kwargs) -> None:
        init(self, *args, **kwargs)
        if raster_res is not None:
            object.__setattr__(self, "render", replace_path(self.render, "raster_res", raster_res))

    __init__.__doc__ = init.__doc__
    return __init__


DeformConfig.__init__ = _with_old_raster_res(DeformConfig.__init__)
DeformConfig.raster_res = property(lambda self: self.render.raster_res,
                                   doc="The old name of render.raster_res (DeformConfig(raster_res=...) sets it).")


def _legacy_items(key: str, value) -> list[tuple[str, object]]:
    """(path, value) pairs of one setting of the old flat config at its new place (None: the
    default, kept)."""
    if key in LEGACY_DROPPED or value is None:
        return []
    if key == "t_range":
        if not isinstance(value, (list, tuple)) or len(value) != 2:
            raise ConfigError(f"t_range={value!r}: expected [t_min, t_max] (now guidance.t_min, guidance.t_max)")
        return [("guidance.t_min", value[0]), ("guidance.t_max", value[1])]
    if key not in LEGACY_PATHS:
        raise ConfigError(f"{key}: not a setting of the old flat DeformConfig")
    return [(LEGACY_PATHS[key], value)]


def apply_settings(config: DeformConfig, items, denoiser: Denoiser | None = None) -> DeformConfig:
    """``config`` with each (dotted path, value) of ``items`` applied in order and checked once, at
    the end (config.apply_paths), so settings checked together may come in any order; the flat
    names of before the sections (LEGACY_PATHS, t_range) are read at their new places.

    A path into a section left ``None`` (camera, late_camera: the denoiser's default) starts from
    ``denoiser``'s resolved section, so ``camera.elevation=[0, 30]`` keeps the bundled model's
    training distance and fov; without a denoiser, from the class defaults (the official ranges)."""
    paths = []
    for key, value in items:
        paths += _legacy_items(key, value) if _is_legacy(key) else [(key, value)]
    start = None
    if denoiser is not None:
        resolved = resolve_config(DeformConfig(), denoiser)
        start = lambda path: get_path(resolved, path)  # noqa: E731
    return apply_paths(config, paths, start=start)


def denoiser_defaults(denoiser: Denoiser) -> dict:
    """{dotted config path: value} for the settings left ``None``, from ``denoiser.profile`` (its
    ModelProfile: the bundled models' measured tables in models/tiny and models/tiny2, the paper's
    for the hub models and for a model registered without a profile, meshup_nb.backend)."""
    profile = denoiser.profile
    camera = denoiser.camera_config()
    late = camera if profile.late_elevation is None else dataclasses.replace(camera, elevation=profile.late_elevation)
    defaults = {"guidance.guidance_scale": denoiser.default_guidance_scale, "camera": camera, "late_camera": late,
                **profile.deform_defaults}
    try:  # a user's profile may name a setting that does not exist, or a value it does not take
        apply_paths(DeformConfig(), defaults.items())
    except ConfigError as exc:
        raise ConfigError(f"model profile {profile.name!r} of {denoiser.name!r}: {exc}") from None
    return defaults


def resolve_config(config: DeformConfig, denoiser: Denoiser) -> DeformConfig:
    """``config`` with every ``None`` default filled in for ``denoiser`` (denoiser_defaults), and
    ``render.out_res`` left None set to the denoiser's resolution (its raster_res raised to at least
    that: a raster coarser than the output has nothing to average down)."""
    defaults = denoiser_defaults(denoiser)
    if config.render.out_res is None:
        res = denoiser.resolution
        config = dataclasses.replace(config, render=dataclasses.replace(
            config.render, raster_res=max(config.render.raster_res, res), out_res=res))
    if config.camera is not None and config.late_camera is None:
        defaults.update(late_camera=config.camera, late_camera_from=1.0)  # the user's views throughout
    for path, value in defaults.items():
        if get_path(config, path) is None:
            config = replace_path(config, path, value)
    return config
