"""Keyframes and the continuous blend space (paper, "continuous concept space").

A few BSD runs at chosen weight vectors (keyframes) give meshes that share the source's
connectivity, so any weight vector inside their hull is reached by interpolating vertices:
barycentric within the Delaunay cell of the keyframe weights that contains it. Exact at
keyframes, continuous across cells, and cheap enough for a slider (a weighted sum of <= N+1 arrays).
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import sys
import time
import warnings
from collections.abc import Sequence
from concurrent.futures import Executor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from meshup_nb.concepts import Concept, as_concepts
from meshup_nb.config import ConfigError
from meshup_nb.deform import DeformConfig, Deformer
from meshup_nb.deform_config import resolve_config
from meshup_nb.export import render_preview
from meshup_nb.fileio import atomic_path, atomic_write_text
from meshup_nb.guidance.bsd import validate_weights
from meshup_nb.mesh import Mesh, unit_box
from meshup_nb.registry import load_denoiser, registered_loaders, resolve_dtype, restore_loaders
from meshup_nb.render import RenderCache, ring_cameras

__all__ = ["simplex_grid", "simplex_grid_size", "BlendSpace", "KeyframeSet", "export_glb_morph", "read_manifest",
           "render_morph_animation"]

MANIFEST = "manifest.json"
SIMPLEX_GRID_LIMIT = 1_000_000  # ~8 MB per concept as float64: far past any grid of deformation runs


def simplex_grid(n_concepts: int, density: int = 2, *, full: bool = True) -> np.ndarray:
    """Weight vectors on the blend simplex: (K, n_concepts) float64.

    density : divisions per edge (1: corners only, 2: corners + edge midpoints, 4: quarters...).
    full : vectors summing to exactly 1 (the concepts share all the weight); otherwise the whole
        BSD domain sum <= 1, whose extra vertex, all zeros, is the source itself.
    """
    if n_concepts < 1 or density < 1:
        raise ValueError(f"need n_concepts >= 1 and density >= 1, got {n_concepts} and {density}")
    count = simplex_grid_size(n_concepts, density, full=full)
    if count > SIMPLEX_GRID_LIMIT:
        raise ValueError(f"simplex_grid({n_concepts}, {density}) has {count} points, more than {SIMPLEX_GRID_LIMIT}; "
                         f"choose a smaller density")
    return _compositions(n_concepts, density, exact=full).astype(np.float64) / density


def simplex_grid_size(n_concepts: int, density: int, *, full: bool = True) -> int:
    """How many weight vectors ``simplex_grid`` gives: C(density + n - 1, n - 1) summing to 1,
    C(density + n, n) with the sum <= 1 domain."""
    return math.comb(density + n_concepts - 1, n_concepts - 1) if full else math.comb(density + n_concepts, n_concepts)


def _compositions(n: int, total: int, exact: bool) -> np.ndarray:
    """(K, n) int64 tuples of non-negative integers summing to ``total`` (``exact``) or at most it,
    in descending lexicographic order (corners first), built directly rather than filtered from
    all (total+1)^n tuples."""
    if n == 1:
        last = [total] if exact else range(total, -1, -1)
        return np.array(list(last), dtype=np.int64)[:, None]
    blocks = []
    for first in range(total, -1, -1):
        rest = _compositions(n - 1, total - first, exact)
        blocks.append(np.column_stack([np.full(len(rest), first, dtype=np.int64), rest]))
    return np.concatenate(blocks)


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


def _mesh_sha256(mesh: Mesh) -> str:
    """The source's geometry as its keyframes depend on it: vertex positions and faces."""
    h = hashlib.sha256(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    return h.hexdigest()


def _flat(data, prefix: str = "") -> dict:
    if isinstance(data, dict):
        out = {}
        for k, v in data.items():
            out.update(_flat(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: data}


def _differing(a: dict, b: dict) -> list[str]:
    # JSON spelling, so a tuple and the list it was written as compare equal
    return sorted(k for k in set(a) | set(b) if json.dumps(a.get(k)) != json.dumps(b.get(k)))


def _grid_of(weights: np.ndarray) -> int | None:
    """The density d with ``simplex_grid(n, d) == weights``, or None."""
    positive = weights[weights > 1e-12]
    if not positive.size:
        return None
    d = int(round(1.0 / positive.min()))
    n = weights.shape[1]
    if d < 1 or simplex_grid_size(n, d) != len(weights):
        return None
    return d if np.allclose(simplex_grid(n, d), weights, rtol=0, atol=1e-9) else None


def _describe_weights(weights: np.ndarray) -> str:
    d = _grid_of(weights)
    if d is not None:
        return f"grid {d} (--grid {d}, simplex_grid({weights.shape[1]}, {d}))"
    shown = np.round(weights[:4], 4).tolist()
    return f"the weights {shown}{' ...' if len(weights) > 4 else ''}"


_STOP = None  # in the workers of KeyframeSet.run's own pool: the event set when the run is interrupted


def _init_worker(stop) -> None:
    """Pool workers ignore Ctrl-C while idle (no traceback per worker); a running Deformer takes
    SIGINT itself, finishes its step and saves its checkpoint. ``stop`` tells them the parent was
    interrupted, also when the SIGINT reached the parent alone (``kill -INT``)."""
    import signal

    global _STOP
    _STOP = stop
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _stopping() -> bool:
    return _STOP is not None and _STOP.is_set()


@contextlib.contextmanager
def _workers_ignore_sigint(active: bool):
    """Ignore SIGINT here while the pool starts its workers (in ``submit``): a spawned worker
    inherits that, so a Ctrl-C while it is still importing gives no traceback. The parent's own
    handler is back before it waits for results. Also used for the few steps of winding the pool
    down that a further Ctrl-C must not cut short."""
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


def _wind_down(executor, futures, progress: bool) -> None:
    """After a Ctrl-C, shut our own pool down: queued keyframes skip themselves (the stop event is
    set), running ones save their checkpoint at their step boundary. A second
    Ctrl-C ends the workers at once, so none is left running after the command."""
    from concurrent.futures import wait

    if progress:
        print("interrupted: the running keyframes stop after their current step and save a checkpoint "
              "(Ctrl-C again to end them at once)", file=sys.stderr, flush=True)
    try:
        wait(futures)
        executor.shutdown(wait=True)
    except KeyboardInterrupt:
        with _workers_ignore_sigint(True):
            _end_workers(executor)
        raise


def _end_workers(executor) -> None:
    if hasattr(executor, "terminate_workers"):  # Python >= 3.14
        executor.terminate_workers()
    else:
        processes = list((getattr(executor, "_processes", None) or {}).values())
        for process in processes:
            process.terminate()
        for process in processes:
            process.join()
    executor.shutdown(wait=True)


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
    optional = dict(source_sha256=str)  # manifests written before it are read without it
    problems += [f"{k!r} must be a {t.__name__}" for k, t in {**types, **optional}.items()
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
    dtype=str, folder=str, index=int, threads=int|None, loaders=registry.registered_loaders()).
    Resumes from the keyframe's own checkpoint.
    """
    import torch

    # a keyframe already queued to this worker when the run was interrupted does not start
    if _stopping():
        raise KeyboardInterrupt(f"keyframe {job['index']} not started: the run was interrupted")
    if job.get("threads"):
        torch.set_num_threads(int(job["threads"]))
    restore_loaders(job.get("loaders", {}))  # a spawned worker or Dask process starts with the built-in names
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
    if not _stopping():  # the model loads for seconds: the parent may have been interrupted meanwhile
        with warnings.catch_warnings():
            # the KeyboardInterrupt below reports it, and the command prints one line for all keyframes
            warnings.filterwarnings("ignore", message="interrupted at step", category=RuntimeWarning)
            deformer.run(progress=False, callbacks=[lambda *_: not _stopping()])
    if deformer.interrupted or _stopping():  # run() saved the checkpoint either way (when it stepped)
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
    # the recorded config last found equal to this one (resolving model defaults may load the model)
    _accepted_config: str | None = field(default=None, init=False, repr=False, compare=False)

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
            source_sha256=_mesh_sha256(self.source),
            n_vertices=self.source.n_vertices,
            keyframes=[dict(index=i, weights=w.tolist(), status="pending") for i, w in enumerate(self.weights)],
        )

    def manifest(self, *, denoiser=None) -> dict:
        """The folder's manifest checked against this set (a fresh one when there is none):
        ValueError naming what differs (concepts, model, source mesh, config, weights).

        denoiser : the loaded Denoiser, to fill the config's model defaults when a manifest written
            before a newer setting existed is compared (loaded by name when needed and not given).
        """
        if not self.manifest_path.is_file():
            return self._fresh_manifest()
        data = read_manifest(self.manifest_path)
        mine = self._fresh_manifest()
        for key in ("concepts", "denoiser", "n_vertices"):
            if json.dumps(data[key], sort_keys=True) != json.dumps(mine[key], sort_keys=True):
                raise ValueError(
                    f"{self.folder} holds keyframes of a different run ({key} differs); use another folder"
                )
        # manifests written before the hash existed cannot be checked; from now on they are
        if data.setdefault("source_sha256", mine["source_sha256"]) != mine["source_sha256"]:
            raise ValueError(
                f"{self.folder} holds keyframes of another source mesh: {self.source.source or 'this mesh'} has "
                f"the same {self.source.n_vertices} vertices but other positions or faces than the mesh they were "
                f"run from; use that source, or another folder"
            )
        self._check_config(data["config"], denoiser)
        self._check_weights(data["keyframes"])
        return data

    def _check_config(self, recorded: dict, denoiser) -> None:
        """ValueError naming the settings that differ, compared with every default filled in, so a
        manifest written before a setting existed matches a run that leaves it at its default."""
        key = json.dumps(recorded, sort_keys=True)
        if key == self._accepted_config:
            return
        try:
            theirs = DeformConfig.from_dict(recorded)
        except ConfigError as exc:
            raise ValueError(f"{self.manifest_path} holds a config this meshup_nb cannot read ({exc}); upgrade "
                             f"meshup_nb to resume it, or use another folder") from exc
        asked, recorded_flat = _flat(self.config.to_dict()), _flat(theirs.to_dict())
        differ = _differing(asked, recorded_flat)
        definite = [k for k in differ if asked.get(k) is not None and recorded_flat.get(k) is not None]
        if definite:
            differ = definite
        elif differ:
            # only model defaults ("None": the denoiser's value) against values: compare them resolved
            denoiser = denoiser if denoiser is not None else load_denoiser(self.denoiser)
            asked = _flat(resolve_config(self.config, denoiser).to_dict())
            recorded_flat = _flat(resolve_config(theirs, denoiser).to_dict())
            differ = _differing(asked, recorded_flat)
        if differ:
            shown = "; ".join(f"{k} {asked.get(k)!r} (folder: {recorded_flat.get(k)!r})" for k in differ[:4])
            more = f" and {len(differ) - 4} more" if len(differ) > 4 else ""
            raise ValueError(f"{self.folder} holds keyframes of a different run (config differs: {shown}{more}); "
                             f"use another folder")
        self._accepted_config = key

    def _check_weights(self, recorded: list[dict]) -> None:
        """Each keyframe's files are named by its index: another grid would pair them with other
        weights (and a checkpoint resumes its own weights), so the weights must match in order."""
        theirs = np.array([k["weights"] for k in recorded], dtype=np.float64)
        if theirs.shape == self.weights.shape and np.allclose(theirs, self.weights, rtol=0, atol=1e-9):
            return
        if theirs.ndim == 2 and theirs.shape[1] == self.weights.shape[1]:
            raise ValueError(
                f"{self.folder} holds the {len(theirs)} keyframes of {_describe_weights(theirs)}, not the "
                f"{len(self.weights)} of {_describe_weights(self.weights)}; rerun with the folder's grid to resume "
                f"them, or use another folder"
            )
        raise ValueError(f"{self.manifest_path}: keyframe weights {theirs.tolist()} do not have one entry per concept "
                         f"({self.weights.shape[1]}); delete the manifest to start the keyframes over")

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
                 threads=threads, loaders=registered_loaders())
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

            context = mp.get_context("spawn")
            stop = context.Event()
            executor = ProcessPoolExecutor(max_workers=max(1, (os.cpu_count() or 2) // 2), mp_context=context,
                                           initializer=_init_worker, initargs=(stop,))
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
            if own:
                # the stop event makes queued keyframes end at once; a cancelled future would break the
                # pool's own clean-up (it sets an exception on it) should the workers have to be ended
                with _workers_ignore_sigint(True):  # a second Ctrl-C waits until the pool can be wound down
                    stop.set()
                    own = False
                _wind_down(executor, futures, progress)
            else:
                for future in futures:
                    future.cancel()
            for future in futures:
                if future not in recorded and future.done() and not future.cancelled() and future.exception() is None:
                    record(future)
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
        """Reopen a keyframe folder from its manifest (learned concepts from their recorded files).
        ``folder`` may also name the folder's manifest.json."""
        folder = Path(folder)
        if folder.is_file() and folder.name == MANIFEST:
            folder = folder.parent
        elif folder.exists() and not folder.is_dir():
            raise ValueError(f"KeyframeSet.open: {folder} is a file, not a keyframe folder; pass the folder that "
                             f"holds {MANIFEST} (the --out of `meshup-nb keyframes`)")
        path = folder / MANIFEST
        if not path.is_file():
            raise FileNotFoundError(f"KeyframeSet.open: {folder} holds no {MANIFEST}, so it is not a keyframe folder; "
                                    f"pass the --out of `meshup-nb keyframes` (or KeyframeSet(...).run()'s folder)")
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
