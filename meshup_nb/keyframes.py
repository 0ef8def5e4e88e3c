"""Keyframes and the continuous blend space (paper, "continuous concept space").

A few BSD runs at chosen weight vectors (keyframes) give meshes that share the source's
connectivity, so any weight vector inside their hull is reached by interpolating vertices:
barycentric within the Delaunay cell of the keyframe weights that contains it. Exact at
keyframes, continuous across cells, and cheap enough for a slider (a weighted sum of <= N+1 arrays).
"""
from __future__ import annotations

import contextlib
import hashlib
import itertools
import json
import os
import time
from collections.abc import Sequence
from concurrent.futures import Executor, as_completed
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from meshup_nb.concepts import Concept, as_concepts
from meshup_nb.deform import DeformConfig, Deformer
from meshup_nb.export import render_preview
from meshup_nb.fileio import atomic_path, atomic_write_text
from meshup_nb.guidance.bsd import validate_weights
from meshup_nb.mesh import Mesh
from meshup_nb.registry import load_denoiser, resolve_dtype
from meshup_nb.render import ring_cameras

__all__ = ["simplex_grid", "BlendSpace", "KeyframeSet", "export_glb_morph", "read_manifest", "render_morph_animation"]

MANIFEST = "manifest.json"


def simplex_grid(n_concepts: int, density: int = 2, *, full: bool = True) -> np.ndarray:
    """Weight vectors on the blend simplex: (K, n_concepts) float64.

    density : divisions per edge (1: corners only, 2: corners + edge midpoints, 4: quarters...).
    full : vectors summing to exactly 1 (the concepts share all the weight); otherwise the whole
        BSD domain sum <= 1, whose extra vertex, all zeros, is the source itself.
    """
    if n_concepts < 1 or density < 1:
        raise ValueError(f"need n_concepts >= 1 and density >= 1, got {n_concepts} and {density}")
    points = []
    for combo in itertools.product(range(density + 1), repeat=n_concepts):
        s = sum(combo)
        if s == density or (not full and s <= density):
            points.append(np.asarray(combo, dtype=np.float64) / density)
    return np.array(sorted(points, key=lambda p: tuple(-p)))


class BlendSpace:
    """Vertex interpolation over keyframes.

    weights : (K,n) keyframe weight vectors; vertices : (K,N,3) their meshes (same connectivity).
    source : (N,3) the undeformed vertices (for the naive baseline).
    """

    def __init__(self, weights: np.ndarray, vertices: np.ndarray, source: np.ndarray | None = None, tol: float = 1e-7):
        W = np.asarray(weights, dtype=np.float64)
        Vk = np.asarray(vertices, dtype=np.float32)
        if W.ndim != 2 or Vk.ndim != 3 or Vk.shape[0] != W.shape[0] or Vk.shape[2] != 3:
            raise ValueError(f"need weights (K,n) and vertices (K,N,3) with the same K, got {W.shape} and {Vk.shape}")
        if len(np.unique(np.round(W, 9), axis=0)) != len(W):
            raise ValueError("two keyframes have the same weight vector; keep one of them")
        self.weights, self.vertices, self.source, self.tol = W, Vk, source, tol
        self._origin = W.mean(axis=0)
        _, s, vt = np.linalg.svd(W - self._origin, full_matrices=False)
        rank = int((s > 1e-9).sum())
        self._basis = vt[:rank].T  # (n, rank): coordinates inside the keyframes' affine hull
        coords = (W - self._origin) @ self._basis
        self._coords = coords
        if rank == 1:
            order = np.argsort(coords[:, 0])
            self._order, self._line = order, coords[order, 0]
        elif rank >= 2:
            from scipy.spatial import Delaunay

            self._delaunay = Delaunay(coords)

    @property
    def n_concepts(self) -> int:
        return self.weights.shape[1]

    def coefficients(self, w: Sequence[float], clamp: bool = False) -> np.ndarray:
        """(K,) barycentric coefficients of the keyframes at weight vector w (non-zero on one cell)."""
        w = np.asarray(w, dtype=np.float64)
        if w.shape != (self.n_concepts,):
            raise ValueError(f"weight vector {w.tolist()} has {w.size} entries; this blend space has {self.n_concepts} concepts")
        q = (w - self._origin) @ self._basis
        off_plane = np.linalg.norm(self._origin + self._basis @ q - w)
        if off_plane > 1e-6 and not clamp:
            raise ValueError(
                f"weight vector {w.tolist()} is off the keyframes' plane by {off_plane:.3g} (e.g. the keyframe "
                f"weights all sum to 1 and this one does not); pass clamp=True to project it"
            )
        lam = np.zeros(len(self.weights))
        rank = self._basis.shape[1]
        if rank == 0:
            lam[0] = 1.0
            return lam
        if rank == 1:
            x, line = float(q[0]), self._line
            if (x < line[0] - self.tol or x > line[-1] + self.tol) and not clamp:
                raise self._outside(w)
            x = min(max(x, line[0]), line[-1])
            i = int(np.clip(np.searchsorted(line, x) - 1, 0, len(line) - 2))
            t = (x - line[i]) / (line[i + 1] - line[i])
            lam[self._order[i]], lam[self._order[i + 1]] = 1 - t, t
            return lam
        tri = self._delaunay
        cell = int(tri.find_simplex(q, tol=self.tol))
        if cell < 0:
            if not clamp:
                raise self._outside(w)
            # the nearest keyframe cell: the one whose barycentrics are least negative
            T = tri.transform
            bary = np.einsum("cij,j->ci", T[:, :rank], q - T[:, rank])
            bary = np.concatenate([bary, 1 - bary.sum(1, keepdims=True)], 1)
            cell = int(np.argmax(bary.min(1)))
            b = np.clip(bary[cell], 0, None)
            b /= b.sum()
        else:
            T = tri.transform[cell]
            b = T[:rank] @ (q - T[rank])
            b = np.append(b, 1 - b.sum())
        lam[tri.simplices[cell]] = b
        return lam

    def _outside(self, w) -> ValueError:
        return ValueError(
            f"weight vector {np.asarray(w).tolist()} lies outside the hull of the keyframe weights "
            f"{self.weights.tolist()}; add keyframes there or pass clamp=True"
        )

    def interpolate(self, w: Sequence[float], clamp: bool = False, out: np.ndarray | None = None) -> np.ndarray:
        """(N,3) float32 vertices at weight vector w."""
        lam = self.coefficients(w, clamp=clamp)
        idx = np.flatnonzero(lam > 1e-12)
        result = np.multiply(self.vertices[idx[0]], np.float32(lam[idx[0]]), out=out)
        for i in idx[1:]:
            result += np.float32(lam[i]) * self.vertices[i]
        return result

    def naive(self, w: Sequence[float]) -> np.ndarray:
        """The paper's naive baseline: blend the single-concept results (corner keyframes) and the
        source linearly, V = sum_j w_j V_j + (1 - sum_j w_j) V_source."""
        w = np.asarray(w, dtype=np.float64)
        V = np.zeros_like(self.vertices[0])
        for j in range(self.n_concepts):
            corner = np.flatnonzero(np.all(np.isclose(self.weights, np.eye(self.n_concepts)[j]), axis=1))
            if corner.size == 0:
                raise ValueError(f"the naive baseline needs the single-concept keyframe of concept {j} (weight 1)")
            V += np.float32(w[j]) * self.vertices[corner[0]]
        rest = 1.0 - w.sum()
        if rest > 1e-9:
            if self.source is None:
                raise ValueError("the naive baseline at sum(w) < 1 needs the source vertices")
            V += np.float32(rest) * self.source.astype(np.float32)
        return V


# ------------------------------------------------------------------------------- running grids
def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _keyframe_file(index: int) -> str:
    return f"keyframe_{index:03d}.npy"


def _ignore_sigint() -> None:
    """Pool workers ignore Ctrl-C while idle (no traceback per worker); a running Deformer takes
    SIGINT itself, finishes its step and saves its checkpoint."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


@contextlib.contextmanager
def _workers_ignore_sigint(active: bool):
    """While the pool starts its workers (in ``submit``), ignore SIGINT here: a spawned worker
    inherits that, so a Ctrl-C while it is still importing gives no traceback. The parent's own
    handler is back before it waits for results."""
    import signal
    import threading

    if not active or threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def read_manifest(path: str | os.PathLike) -> dict:
    """A keyframe folder's manifest.json, checked: ValueError naming the file and what is wrong
    (invalid JSON, missing keys, wrong types, keyframe entries out of order)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path} is not valid JSON ({exc}); delete it to start the keyframes over") from exc
    types = dict(concepts=list, config=dict, denoiser=str, n_vertices=int, keyframes=list)
    problems = [f"missing {k!r}" for k in types if not isinstance(data, dict) or k not in data] if isinstance(data, dict) \
        else ["not a JSON object"]
    problems += [f"{k!r} must be a {t.__name__}" for k, t in types.items()
                 if isinstance(data, dict) and k in data and not isinstance(data[k], t)]
    if not problems:
        for i, entry in enumerate(data["keyframes"]):
            if not isinstance(entry, dict) or not isinstance(entry.get("weights"), list):
                problems.append(f"keyframes[{i}] must be an object with a 'weights' list")
            elif entry.get("index", i) != i:
                problems.append(f"keyframes[{i}] has index {entry.get('index')!r}")
            elif entry.get("status") == "done" and (entry.get("file") != _keyframe_file(i)
                                                     or not isinstance(entry.get("sha256"), str)):
                problems.append(f"keyframes[{i}] is 'done' but names file {entry.get('file')!r} "
                                f"(expected {_keyframe_file(i)!r} with its sha256)")
    if problems:
        raise ValueError(f"{path} is not a valid keyframe manifest: {'; '.join(problems)}. Delete it (finished "
                         f"keyframes are then run again) or restore it")
    return data


def run_keyframe(job: dict) -> dict:
    """Run one keyframe (in any process or on any Dask worker) and write it atomically.

    job : dict(source=Mesh, concepts=[...], weights=[...], config=dict, denoiser=str, device=str,
    dtype=str, folder=str, index=int, threads=int|None). Resumes from the keyframe's own checkpoint.
    """
    import torch

    if job.get("threads"):
        torch.set_num_threads(int(job["threads"]))
    denoiser = load_denoiser(job["denoiser"], device=job["device"],
                             dtype=resolve_dtype(job.get("dtype", "float32"), job["device"]))
    folder = Path(job["folder"])
    ckpt = folder / f"keyframe_{job['index']:03d}.ckpt.pt"
    t0 = time.perf_counter()
    if ckpt.is_file():
        deformer = Deformer.resume(ckpt, source=job["source"], denoiser=denoiser, device=job["device"])
    else:
        concepts = [Concept.from_dict(c, folder=folder) for c in job["concepts"]]  # learned artifacts by file
        deformer = Deformer(job["source"], concepts, job["weights"], denoiser=denoiser,
                            config=DeformConfig.from_dict(job["config"]), checkpoint=ckpt, device=job["device"])
    deformer.run(progress=False)
    if deformer.interrupted:
        raise KeyboardInterrupt(f"keyframe {job['index']} interrupted")
    V = deformer.result_vertices(source_units=True).astype(np.float32)
    out = folder / _keyframe_file(job["index"])
    with atomic_path(out) as tmp:
        np.save(tmp, V)
    ckpt.unlink(missing_ok=True)
    return dict(index=job["index"], file=out.name, sha256=_sha256(out), seconds=round(time.perf_counter() - t0, 2),
                metrics=deformer.metrics())


@dataclass
class KeyframeSet:
    """One Deformer run per weight vector, stored in ``folder`` with a manifest.

    An interrupted grid resumes: keyframes whose file exists and matches the manifest's checksum
    are skipped; a half-written one (no rename happened) is run again.
    """

    source: Mesh
    concepts: list[Concept]
    weights: np.ndarray
    folder: Path
    config: object = None  # DeformConfig; None: the denoiser's defaults
    denoiser: str = "tiny"
    device: str = "cpu"  # where each keyframe runs ("cuda" on GPU workers)
    dtype: str = "float32"  # the model's weights in each worker: registry.resolve_dtype ("auto" per worker)

    def __post_init__(self) -> None:
        if not isinstance(self.source, Mesh):
            self.source = Mesh.load(self.source)
        self.concepts = as_concepts(self.concepts)
        self.weights = np.atleast_2d(np.asarray(self.weights, dtype=np.float64))
        for w in self.weights:
            validate_weights(w, len(self.concepts))
        self.folder = Path(self.folder)
        self.config = self.config or DeformConfig()

    # -------------------------------------------------------------------- manifest
    @property
    def manifest_path(self) -> Path:
        return self.folder / MANIFEST

    def _fresh_manifest(self) -> dict:
        return dict(
            concepts=[c.to_dict(self.folder) for c in self.concepts],  # learned artifacts by file, sha256, model
            config=self.config.to_dict(),
            denoiser=self.denoiser,
            source=self.source.source,
            n_vertices=self.source.n_vertices,
            keyframes=[dict(index=i, weights=w.tolist(), status="pending") for i, w in enumerate(self.weights)],
        )

    def manifest(self) -> dict:
        if not self.manifest_path.is_file():
            return self._fresh_manifest()
        data = read_manifest(self.manifest_path)
        mine = self._fresh_manifest()
        for key in ("concepts", "config", "denoiser", "n_vertices"):
            if json.dumps(data[key], sort_keys=True) != json.dumps(mine[key], sort_keys=True):
                raise ValueError(
                    f"{self.folder} holds keyframes of a different run ({key} differs); use another folder"
                )
        known = {tuple(np.round(k["weights"], 9)): k for k in data["keyframes"]}
        data["keyframes"] = [
            dict(known.get(tuple(np.round(w, 9)), dict(weights=w.tolist(), status="pending")), index=i)
            for i, w in enumerate(self.weights)
        ]
        return data

    def _is_done(self, entry: dict) -> bool:
        if entry.get("status") != "done":
            return False
        if entry.get("file") != _keyframe_file(entry["index"]):  # an edited entry naming another keyframe's file
            return False
        path = self.folder / entry["file"]
        return path.is_file() and _sha256(path) == entry.get("sha256")

    def pending(self) -> list[int]:
        return [k["index"] for k in self.manifest()["keyframes"] if not self._is_done(k)]

    # -------------------------------------------------------------------- running
    def jobs(self, threads: int | None = None) -> list[dict]:
        manifest = self.manifest()
        concepts = manifest["concepts"]
        return [
            dict(source=self.source, concepts=concepts, weights=self.weights[i].tolist(), config=self.config.to_dict(),
                 denoiser=self.denoiser, device=self.device, dtype=self.dtype, folder=str(self.folder), index=i,
                 threads=threads)
            for i in self.pending()
        ]

    def run(self, executor: Executor | None = None, *, threads: int | None = None, progress: bool = True) -> KeyframeSet:
        """Run every pending keyframe on ``executor`` (any concurrent.futures.Executor; a
        ``dask.distributed.Client`` is accepted too). Default: a local process pool of one worker
        per two cores. The manifest is updated as each keyframe finishes."""
        from tqdm.auto import tqdm

        self.folder.mkdir(parents=True, exist_ok=True)
        manifest = self.manifest()
        atomic_write_text(self.manifest_path, json.dumps(manifest, indent=2))
        jobs = self.jobs(threads)
        if not jobs:
            return self
        own = executor is None
        if own:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            executor = ProcessPoolExecutor(max_workers=max(1, (os.cpu_count() or 2) // 2), mp_context=mp.get_context("spawn"),
                                           initializer=_ignore_sigint)
        elif hasattr(executor, "get_executor"):  # dask.distributed.Client
            executor = executor.get_executor()
        futures, recorded = {}, set()

        def record(future) -> None:
            result = future.result()
            manifest["keyframes"][result["index"]].update(
                status="done", file=result["file"], sha256=result["sha256"], seconds=result["seconds"],
                metrics=result["metrics"])
            atomic_write_text(self.manifest_path, json.dumps(manifest, indent=2))
            recorded.add(future)

        try:
            with _workers_ignore_sigint(own):
                futures = {executor.submit(run_keyframe, job): job["index"] for job in jobs}
            for future in tqdm(as_completed(futures), total=len(futures), desc="keyframes", disable=not progress):
                record(future)
        except KeyboardInterrupt:
            # Ctrl-C: nothing new starts; keyframes that finished meanwhile are recorded, the running
            # ones stop at their step boundary and keep a checkpoint for the rerun
            for future in futures:
                future.cancel()
            for future in futures:
                if future not in recorded and future.done() and not future.cancelled() and future.exception() is None:
                    record(future)
            if own:
                executor.shutdown(wait=False, cancel_futures=True)
                own = False
            raise
        finally:
            if own:
                executor.shutdown()
        return self

    # -------------------------------------------------------------------- results
    def vertices(self) -> np.ndarray:
        """(K,N,3) float32 keyframe vertices in the source's units; every keyframe must be done."""
        missing = self.pending()
        if missing:
            raise RuntimeError(f"keyframes {missing} of {self.folder} are not finished; call run() first")
        return np.stack([np.load(self.folder / _keyframe_file(i)) for i in range(len(self.weights))])

    def blend_space(self) -> BlendSpace:
        return BlendSpace(self.weights, self.vertices(), source=self.source.vertices)

    @classmethod
    def open(cls, folder: str | os.PathLike, source: Mesh | str | None = None) -> KeyframeSet:
        """Reopen a keyframe folder from its manifest (learned concepts from their recorded files)."""
        folder = Path(folder)
        path = folder / MANIFEST
        data = read_manifest(path)
        source = source if source is not None else data["source"]
        if source is None:
            raise ValueError(f"{folder}'s source mesh was built in memory; pass source=")
        try:
            concepts = [Concept.from_dict(c, folder=folder) for c in data["concepts"]]
            config = DeformConfig.from_dict(data["config"])
        except ValueError as exc:  # ConceptArtifactError stays one, for callers that tell them apart
            raise type(exc)(f"{path}: {exc}") from exc
        return cls(source, concepts, np.array([k["weights"] for k in data["keyframes"]]), folder,
                   config=config, denoiser=data["denoiser"])

    def export(self, out: str | os.PathLike | None = None, *, per_keyframe: str = ".obj", gif: bool = True,
               mp4: bool = False, path_weights: np.ndarray | None = None) -> dict:
        """GLB with keyframes as morph targets, one mesh file per keyframe, and a morph animation."""
        out = Path(out) if out is not None else self.folder
        out.mkdir(parents=True, exist_ok=True)
        Vk = self.vertices()
        names = [" + ".join(f"{c.name} {w:.2f}" for c, w in zip(self.concepts, wv) if w > 0) or "source"
                 for wv in self.weights]
        paths = {"glb": export_glb_morph(self.source, Vk, out / "blend_space.glb", target_names=names)}
        for i, V in enumerate(Vk):
            paths[f"keyframe_{i}"] = self.source.save(out / f"keyframe_{i:03d}{per_keyframe}", vertices=V)
        if gif or mp4:
            space = self.blend_space()
            if path_weights is None:
                path_weights = _default_path(self.weights)
            for kind, enabled in (("gif", gif), ("mp4", mp4)):
                if enabled:
                    paths[kind] = render_morph_animation(self.source, space, path_weights, out / f"blend_path.{kind}",
                                                         labels=[c.name for c in self.concepts])
        return paths


def _default_path(weights: np.ndarray, frames_per_leg: int = 8) -> np.ndarray:
    """A closed path through the keyframes in the order given."""
    pts = list(weights) + [weights[0]]
    path = [a + (b - a) * t for a, b in zip(pts[:-1], pts[1:]) for t in np.linspace(0, 1, frames_per_leg, endpoint=False)]
    return np.array(path)


# ------------------------------------------------------------------------------------- exports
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
    lo, hi = space.vertices.reshape(-1, 3).min(0), space.vertices.reshape(-1, 3).max(0)
    center, scale = (lo + hi) / 2, 1.0 / max(float((hi - lo).max()), 1e-9)
    cam_V = torch.as_tensor((space.vertices.reshape(-1, 3) - center) * scale, dtype=torch.float32)
    camera = ring_cameras(1, cam_V, elevation=20.0, distance=3.0, fov=45.0)
    for w in path_weights:
        V = (space.interpolate(w, clamp=True) - center) * scale
        frame = Image.fromarray(render_preview(V, source.faces, camera, resolution)[0])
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
