"""The config tree: frozen sections, type checks from the fields, dotted paths, dict round trips."""
import dataclasses
import json

import pytest

from meshup_nb.config import ConfigError, flat_dict, from_dict, get_path, replace_path, to_dict
from meshup_nb.deform import DeformConfig
from meshup_nb.guidance import GuidanceConfig
from meshup_nb.render import CameraConfig
from meshup_nb.roi import ROIConfig


def test_every_section_is_frozen():
    config = DeformConfig()
    for section in (config, config.guidance, config.roi, CameraConfig()):
        field = dataclasses.fields(section)[0].name
        with pytest.raises(dataclasses.FrozenInstanceError):
            setattr(section, field, getattr(section, field))
    changed = replace_path(config, "guidance.max_batch", 4)
    assert changed.guidance.max_batch == 4 and config.guidance.max_batch is None  # the original is unchanged


def test_every_guidance_field_is_reachable_from_deform_config():
    config = DeformConfig()
    values = dict(guidance_scale=20.0, cfg="modified", t_min=0.1, t_max=0.9, t_max_final=0.5, anneal_end=20,
                  anneal_start=10, weighting="fantasia3d", grad_clip=1.0, nonfinite="raise", max_batch=3,
                  blend_layers=("up_*",), mask_layers=("mid_*",), capture_layers=("down_*",), capture_branch="blend",
                  blend_text_embedding=False, timesteps="per_view")
    assert set(values) == {f.name for f in dataclasses.fields(GuidanceConfig)}
    for name, value in values.items():
        config = replace_path(config, f"guidance.{name}", value)
    assert config.guidance == GuidanceConfig(**values)


def test_round_trip_through_json():
    config = DeformConfig(iterations=7, guidance=GuidanceConfig(max_batch=2, capture_layers=("a*",), capture_branch=1),
                          roi=ROIConfig(reduction="sum", proximity=0.1), camera=CameraConfig(elevation=(10.0, 20.0)),
                          late_camera_from=0.5)
    back = DeformConfig.from_dict(json.loads(json.dumps(config.to_dict())))
    assert back == config and back.camera.elevation == (10.0, 20.0)  # lists come back as tuples
    assert DeformConfig.from_dict({"guidance": {"max_batch": 3}}).guidance.cfg == "auto"  # partial: parent's default
    with pytest.raises(ConfigError, match="roi.nope: not a setting of ROIConfig; choose from"):
        DeformConfig.from_dict({"roi": {"nope": 1}})


def test_old_flat_config_dicts_still_load():
    old = dict(iterations=5, lr=0.0025, views=2, reg_weight=None, guidance_scale=12.0, cfg="modified",
               t_range=[0.1, 0.8], camera=None, late_camera=None, late_camera_from=None, raster_res=64,
               roi=dict(threshold=0.7, reduction="mean", roi_resolution=32), roi_proximity=0.0, roi_warmup=0.3,
               inverse_mask_weight=0.5, final_masked_solve="never", masked_solve_outside="identity",
               checkpoint_every=50, snapshot_every=0, seed=1)
    config = DeformConfig.from_dict(old)
    g, r = config.guidance, config.roi
    assert (g.guidance_scale, g.cfg, g.t_min, g.t_max) == (12.0, "modified", 0.1, 0.8)
    assert (r.threshold, r.proximity, r.warmup, r.inverse_mask_weight) == (0.7, 0.0, 0.3, 0.5)
    assert (r.final_masked_solve, r.masked_solve_outside, config.seed) == ("never", "identity", 1)


@pytest.mark.parametrize("make, message", [
    (lambda: ROIConfig(reduction="median"), "reduction='median': expected 'sum' | 'mean' or None"),
    (lambda: ROIConfig(final_masked_solve="sometimes"), "allowed values are 'auto' | 'always' | 'never'"),
    (lambda: GuidanceConfig(capture_branch="middle"), "capture_branch='middle': expected 'plain' | 'blend' or int"),
    (lambda: GuidanceConfig(max_batch="4"), "max_batch='4': expected int or None"),
    (lambda: DeformConfig(views=2.0), "views=2.0: expected int"),
    (lambda: DeformConfig(guidance="standard"), "guidance='standard': expected a GuidanceConfig object"),
    (lambda: CameraConfig(fov=(90.0, 30.0)), "fov range"),
])
def test_types_and_modes_are_checked_from_the_fields(make, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)").replace("|", r"\|")):
        make()


def test_values_are_normalised_to_the_field_types():
    camera = CameraConfig(elevation=[0, 30])
    assert camera.elevation == (0.0, 30.0) and isinstance(camera.elevation[0], float)
    assert GuidanceConfig(t_min=0, t_max=1).t_max == 1.0


def test_paths_name_the_bad_part():
    config = DeformConfig()
    assert get_path(config, "roi.threshold") == 0.8
    with pytest.raises(ConfigError, match="'thresh' is not a setting of ROIConfig"):
        replace_path(config, "roi.thresh", 0.7)
    with pytest.raises(ConfigError, match=r"roi.threshold=2: ROI threshold must be in \(0, 1\)"):
        replace_path(config, "roi.threshold", 2)
    assert replace_path(config, "camera.near", 0.1).camera == CameraConfig(near=0.1)  # None section: class defaults
    assert from_dict(ROIConfig, to_dict(ROIConfig(warmup=0.0))) == ROIConfig(warmup=0.0)


@pytest.mark.parametrize("order", [
    ["guidance.t_max_final=0.5", "guidance.anneal_start=100", "guidance.anneal_end=500"],  # start past end midway
    ["guidance.anneal_end=500", "guidance.t_max_final=0.5", "guidance.anneal_start=100"],
])
def test_settings_checked_together_may_come_in_any_order(order):
    from meshup_nb.deform_config import apply_settings

    items = [(path, json.loads(value)) for path, _, value in (item.partition("=") for item in order)]
    g = apply_settings(DeformConfig(), items).guidance
    assert (g.t_max_final, g.anneal_start, g.anneal_end) == (0.5, 100, 500)
    # the finished tree is still checked: an end before the start fails, naming both
    with pytest.raises(ConfigError, match="guidance: anneal_end 50 is before anneal_start 100"):
        apply_settings(DeformConfig(), [*items, ("guidance.anneal_end", 50)])


def test_a_path_into_the_models_section_starts_from_the_models_values():
    from meshup_nb.deform_config import apply_settings
    from meshup_nb.registry import load_denoiser

    den = load_denoiser("tiny")
    trained = den.camera_config()
    assert (trained.distance, trained.fov) != (CameraConfig().distance, CameraConfig().fov)  # (3, 4), (45, 60)
    camera = apply_settings(DeformConfig(), [("camera.elevation", [0, 30])], den).camera
    assert camera == dataclasses.replace(trained, elevation=(0.0, 30.0))
    config = apply_settings(DeformConfig(), [("late_camera", {"fov": [50, 55]})], den)
    assert config.late_camera == dataclasses.replace(trained, fov=(50.0, 55.0)) and config.camera is None
    # an explicit section, or no model to ask, keeps the class defaults as replace_path does
    assert apply_settings(DeformConfig(), [("camera.elevation", [0, 30])]).camera == CameraConfig(elevation=(0, 30))
    given = DeformConfig(camera=CameraConfig(fov=(20, 40)))
    assert apply_settings(given, [("camera.elevation", [0, 30])], den).camera == CameraConfig(fov=(20, 40),
                                                                                             elevation=(0, 30))


def test_render_is_a_section_of_the_tree_and_raster_res_its_old_name():
    from meshup_nb.deform_config import apply_settings
    from meshup_nb.render import RenderConfig

    c = apply_settings(DeformConfig(), [("render.raster_res", 256), ("render.normals", "vertex")])
    assert (c.render.raster_res, c.render.normals, c.render.out_res) == (256, "vertex", None)
    assert DeformConfig.from_dict(json.loads(json.dumps(c.to_dict()))) == c
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.render.raster_res = 64
    # the old top-level name: a keyword, a --set path and a key of the dicts written before the section
    assert DeformConfig(raster_res=64).render == RenderConfig(raster_res=64, out_res=None) == \
        apply_settings(DeformConfig(), [("raster_res", 64)]).render
    assert DeformConfig(raster_res=64).raster_res == 64 and "raster_res" not in DeformConfig().to_dict()
    assert dataclasses.replace(DeformConfig(raster_res=64), lr=0.1).render.raster_res == 64  # kept by replace
    assert dataclasses.replace(DeformConfig(raster_res=64), raster_res=32).render.raster_res == 32
    old = DeformConfig().to_dict()
    del old["render"]
    assert DeformConfig.from_dict({**old, "raster_res": 48}).render.raster_res == 48
    for items, message in [([("render.normals", "smooth")], "render.normals='smooth': allowed values are"),
                           ([("render.out_res", 256)], "out_res=256 exceeds raster_res=128"),
                           ([("raster_res", 0)], "render.raster_res=0: must be >= 1"),
                           ([("render.background", [1, 1, 2])], r"render.background\[2\]=2.0: must be >= 0 and <= 1")]:
        with pytest.raises(ConfigError, match=message):
            apply_settings(DeformConfig(), items)


def test_resolving_fills_the_render_section_from_the_denoiser():
    from tiny_random import random_tiny_denoiser

    from meshup_nb.deform_config import resolve_config
    from meshup_nb.render import RenderConfig

    den = random_tiny_denoiser()  # 32 px
    assert resolve_config(DeformConfig(), den).render == RenderConfig(raster_res=128, out_res=32)
    # a raster below the model's side is raised to it, as the Deformer always rendered
    assert resolve_config(DeformConfig(raster_res=16), den).render == RenderConfig(raster_res=32, out_res=32)
    given = replace_path(DeformConfig(), "render", {"out_res": 24, "raster_res": 48, "normals": "vertex"})
    assert resolve_config(given, den).render == given.render  # an explicit out_res is the user's
    resolved = resolve_config(DeformConfig(), den)
    assert resolve_config(resolved, den) == resolved


def test_the_flat_dict_names_every_setting_by_its_dotted_path():
    config = replace_path(DeformConfig(), "roi.threshold", 0.7)
    flat = flat_dict(to_dict(config))
    assert flat["roi.threshold"] == 0.7 and flat["views"] == config.views
    assert len(flat) > 20 and all(get_path(config, path) == value for path, value in flat.items())
