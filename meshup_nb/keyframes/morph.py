"""A blend space out of the notebook: a GLB whose morph targets are the keyframes (Blender, three.js
and game engines play it), and a GIF or MP4 of the blend along a path of weight vectors."""
from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from meshup_nb.export import render_preview
from meshup_nb.keyframes.blend import BlendSpace
from meshup_nb.mesh import Mesh, unit_box
from meshup_nb.render import RenderCache, ring_cameras

__all__ = ["export_glb_morph", "render_morph_animation"]


def export_glb_morph(source: Mesh, keyframes: np.ndarray, path: str | os.PathLike,
                     target_names: Sequence[str] | None = None) -> Path:
    """A GLB holding the source mesh (file layout: UVs and texture kept) with one morph target per
    keyframe (POSITION deltas), so Blender, three.js and game engines can play the blend space.

    keyframes : (K,N,3) geometry vertices in the source's units.
    """
    import io

    import pygltflib as g

    base, faces = source.file_layout()
    base = base.astype(np.float32)
    deltas = [source.file_layout(V)[0].astype(np.float32) - base for V in keyframes]
    blobs, views, accessors = [], [], []

    def add(array: np.ndarray, component: int, kind: str, target: int | None, minmax: bool = False) -> int:
        data = np.ascontiguousarray(array).tobytes()
        offset = sum(len(b) for b in blobs)
        pad = (-len(data)) % 4
        blobs.append(data + b"\0" * pad)
        views.append(g.BufferView(buffer=0, byteOffset=offset, byteLength=len(data), target=target))
        acc = g.Accessor(bufferView=len(views) - 1, componentType=component, count=len(array), type=kind)
        if minmax:
            acc.min, acc.max = array.min(0).tolist(), array.max(0).tolist()
        accessors.append(acc)
        return len(accessors) - 1

    pos = add(base, g.FLOAT, g.VEC3, g.ARRAY_BUFFER, minmax=True)
    idx = add(faces.astype(np.uint32).ravel(), g.UNSIGNED_INT, g.SCALAR, g.ELEMENT_ARRAY_BUFFER)
    attributes = g.Attributes(POSITION=pos)
    materials, textures, images, samplers = [], [], [], []
    if source.uv is not None:
        uv = source.uv.astype(np.float32).copy()
        uv[:, 1] = 1.0 - uv[:, 1]  # glTF's texture origin is the top-left corner
        attributes.TEXCOORD_0 = add(uv, g.FLOAT, g.VEC2, g.ARRAY_BUFFER)
        if source.texture is not None:
            buf = io.BytesIO()
            source.texture.save(buf, format="PNG")
            png = buf.getvalue()
            offset = sum(len(b) for b in blobs)
            blobs.append(png + b"\0" * ((-len(png)) % 4))
            views.append(g.BufferView(buffer=0, byteOffset=offset, byteLength=len(png)))
            images.append(g.Image(bufferView=len(views) - 1, mimeType="image/png"))
            samplers.append(g.Sampler())
            textures.append(g.Texture(source=0, sampler=0))
            materials.append(g.Material(pbrMetallicRoughness=g.PbrMetallicRoughness(
                baseColorTexture=g.TextureInfo(index=0), metallicFactor=0.0, roughnessFactor=1.0)))
    elif source.vertex_colors is not None:
        attributes.COLOR_0 = add(source.vertex_colors.astype(np.float32) / 255.0, g.FLOAT, g.VEC4, g.ARRAY_BUFFER)
    targets = [g.Attributes(POSITION=add(d, g.FLOAT, g.VEC3, g.ARRAY_BUFFER, minmax=True)) for d in deltas]
    names = list(target_names) if target_names is not None else [f"keyframe_{i}" for i in range(len(deltas))]
    primitive = g.Primitive(attributes=attributes, indices=idx, targets=targets, material=0 if materials else None)
    gltf = g.GLTF2(
        scene=0,
        scenes=[g.Scene(nodes=[0])],
        nodes=[g.Node(mesh=0)],
        meshes=[g.Mesh(primitives=[primitive], weights=[0.0] * len(targets), extras={"targetNames": names})],
        accessors=accessors,
        bufferViews=views,
        buffers=[g.Buffer(byteLength=sum(len(b) for b in blobs))],
        materials=materials,
        textures=textures,
        images=images,
        samplers=samplers,
    )
    gltf.set_binary_blob(b"".join(blobs))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    gltf.save_binary(str(path))
    return path


def render_morph_animation(
    source: Mesh,
    space: BlendSpace,
    path_weights: np.ndarray,
    out: str | os.PathLike,
    *,
    labels: Sequence[str] | None = None,
    resolution: int = 192,
    fps: int = 12,
) -> Path:
    """Render the blend along a path of weight vectors to a GIF or MP4, each frame captioned with
    the concept weights."""
    import imageio.v2 as imageio
    import torch
    from PIL import Image, ImageDraw

    labels = list(labels) if labels is not None else [f"c{j}" for j in range(space.n_concepts)]
    frames = []
    box = unit_box(space.vertices, "render_morph_animation")  # one box for every frame: sizes compare
    camera = ring_cameras(1, torch.as_tensor(box.apply(space.vertices.reshape(-1, 3)), dtype=torch.float32),
                          elevation=20.0, distance=3.0, fov=45.0)
    cache = RenderCache()
    for w in path_weights:
        V = box.apply(space.interpolate(w, clamp=True))
        frame = Image.fromarray(render_preview(V, source.faces, camera, resolution, cache=cache)[0])
        ImageDraw.Draw(frame).text((6, 4), "  ".join(f"{n} {x:.2f}" for n, x in zip(labels, w)), fill=(20, 20, 20))
        frames.append(np.asarray(frame))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.suffix.lower() == ".gif":
        # imageio >= 2.28 (pillow plugin) reads GIF durations in milliseconds, not seconds
        imageio.mimsave(out, frames, duration=1000.0 / fps, loop=0)
    else:
        with imageio.get_writer(out, fps=fps, codec="libx264", macro_block_size=16) as writer:
            for f in frames:
                writer.append_data(f)
    return out
