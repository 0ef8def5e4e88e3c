"""KeyframeSet: a grid of Deformer runs over the blend simplex kept in one folder with its manifest,
checked against the run asked for (concepts, model, source mesh, config, weights) so that an
interrupted grid resumes and another run's folder is refused; its results as a BlendSpace and as
exported files."""
from __future__ import annotations

import json
import os
from concurrent.futures import Executor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from meshup_nb.concepts import Concept, as_concepts, concept_records
from meshup_nb.config import ConfigError, flat_dict
from meshup_nb.deform import DeformConfig
from meshup_nb.deform_config import resolve_config
from meshup_nb.fileio import atomic_write_text
from meshup_nb.guidance.bsd import validate_weights
from meshup_nb.keyframes.blend import BlendSpace, closed_path, describe_weights
from meshup_nb.keyframes.manifest import MANIFEST, file_sha256, keyframe_file, mesh_sha256, read_manifest
from meshup_nb.keyframes.morph import export_glb_morph, render_morph_animation
from meshup_nb.keyframes.workers import run_jobs
from meshup_nb.mesh import Mesh
from meshup_nb.registry import load_denoiser, registered_loaders

__all__ = ["KeyframeSet"]


def _differing(a: dict, b: dict) -> list[str]:
    # JSON spelling, so a tuple and the list it was written as compare equal
    return sorted(k for k in set(a) | set(b) if json.dumps(a.get(k)) != json.dumps(b.get(k)))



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
            concepts=concept_records(self.concepts, self.folder),  # learned artifacts by file, sha256, model
            config=self.config.to_dict(),
            denoiser=self.denoiser,
            source=self.source.source,
            source_sha256=mesh_sha256(self.source),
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
        asked, recorded_flat = flat_dict(self.config.to_dict()), flat_dict(theirs.to_dict())
        differ = _differing(asked, recorded_flat)
        definite = [k for k in differ if asked.get(k) is not None and recorded_flat.get(k) is not None]
        if definite:
            differ = definite
        elif differ:
            # only model defaults ("None": the denoiser's value) against values: compare them resolved
            denoiser = denoiser if denoiser is not None else load_denoiser(self.denoiser)
            asked = flat_dict(resolve_config(self.config, denoiser).to_dict())
            recorded_flat = flat_dict(resolve_config(theirs, denoiser).to_dict())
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
                f"{self.folder} holds the {len(theirs)} keyframes of {describe_weights(theirs)}, not the "
                f"{len(self.weights)} of {describe_weights(self.weights)}; rerun with the folder's grid to resume "
                f"them, or use another folder"
            )
        raise ValueError(f"{self.manifest_path}: keyframe weights {theirs.tolist()} do not have one entry per concept "
                         f"({self.weights.shape[1]}); delete the manifest to start the keyframes over")

    def _is_done(self, entry: dict) -> bool:
        if entry.get("status") != "done":
            return False
        if entry.get("file") != keyframe_file(entry["index"]):  # an edited entry naming another keyframe's file
            return False
        path = self.folder / entry["file"]
        return path.is_file() and file_sha256(path) == entry.get("sha256")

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
        per two cores. The manifest is updated as each keyframe finishes; after a Ctrl-C it holds
        every keyframe that finished, and a rerun resumes the rest (workers.run_jobs)."""
        self.folder.mkdir(parents=True, exist_ok=True)
        manifest = self.manifest()
        atomic_write_text(self.manifest_path, json.dumps(manifest, indent=2))
        jobs = self.jobs(threads)
        if not jobs:
            return self

        def record(result: dict) -> None:
            manifest["keyframes"][result["index"]].update(
                status="done", file=result["file"], sha256=result["sha256"], seconds=result["seconds"],
                metrics=result["metrics"])
            atomic_write_text(self.manifest_path, json.dumps(manifest, indent=2))

        run_jobs(jobs, record, executor, progress=progress)
        return self

    # -------------------------------------------------------------------- results
    def vertices(self) -> np.ndarray:
        """(K,N,3) float32 keyframe vertices in the source's units; every keyframe must be done."""
        missing = self.pending()
        if missing:
            raise RuntimeError(f"keyframes {missing} of {self.folder} are not finished; call run() first")
        return np.stack([np.load(self.folder / keyframe_file(i)) for i in range(len(self.weights))])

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
                path_weights = closed_path(self.weights)
            for kind, enabled in (("gif", gif), ("mp4", mp4)):
                if enabled:
                    paths[kind] = render_morph_animation(self.source, space, path_weights, out / f"blend_path.{kind}",
                                                         labels=[c.name for c in self.concepts])
        return paths
