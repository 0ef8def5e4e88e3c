"""Differentiable multi-view renderer (pure torch, optional nvdiffrast), cameras, vertex<->pixel maps."""
from .cache import RenderCache
from .cameras import (
                       CameraConfig,
                       Cameras,
                       look_at,
                       orbit_cameras,
                       perspective,
                       ring_cameras,
                       sample_cameras,
)
from .pixelmap import (
                       fine_enough_for_visibility,
                       rasterize_vertex_field,
                       reusable_for,
                       splat_to_vertices,
                       vertex_pixel_map,
)
from .raster import Fragments, face_adjacency, project, rasterize
from .shading import (
                       RenderConfig,
                       RenderOutput,
                       antialias,
                       face_normals,
                       render,
                       vertex_normals,
)

__all__ = [
    "CameraConfig", "Cameras", "look_at", "orbit_cameras", "perspective", "ring_cameras", "sample_cameras",
    "Fragments", "RenderCache", "face_adjacency", "project", "rasterize",
    "fine_enough_for_visibility", "rasterize_vertex_field", "reusable_for", "splat_to_vertices", "vertex_pixel_map",
    "RenderConfig", "RenderOutput", "antialias", "face_normals", "render", "vertex_normals",
]
