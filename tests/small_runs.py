"""The small run config the blend-field and painted-field tests share."""
from meshup_nb.blendfield import FieldConfig
from meshup_nb.config import replace_path
from meshup_nb.deform import DeformConfig


def small_config(degree: int = 2, **kw) -> DeformConfig:
    """4 iterations, 2 views, a 64 px raster, a checkpoint every 2 steps, a degree-``degree`` field
    (0: a plain run); keyword names may be dotted paths given with "__" (roi__warmup=0.5)."""
    config = DeformConfig(iterations=4, views=2, raster_res=64, checkpoint_every=2, field=FieldConfig(degree=degree))
    for key, value in kw.items():
        config = replace_path(config, key.replace("__", "."), value)
    return config
