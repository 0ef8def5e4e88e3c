"""A keyframe folder's files: the manifest.json that records a grid's run and each keyframe's
status, the keyframe files it names, and the checksums that tell a finished keyframe from a
half-written or edited one."""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np

from meshup_nb.mesh import Mesh

__all__ = ["MANIFEST", "file_sha256", "keyframe_file", "mesh_sha256", "read_manifest"]

MANIFEST = "manifest.json"


def file_sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def keyframe_file(index: int) -> str:
    return f"keyframe_{index:03d}.npy"


def mesh_sha256(mesh: Mesh) -> str:
    """The source's geometry as its keyframes depend on it: vertex positions and faces."""
    h = hashlib.sha256(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    return h.hexdigest()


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
            elif entry.get("status") == "done" and (entry.get("file") != keyframe_file(i)
                                                     or not isinstance(entry.get("sha256"), str)):
                problems.append(f"keyframes[{i}] is 'done' but names file {entry.get('file')!r} "
                                f"(expected {keyframe_file(i)!r} with its sha256)")
    if problems:
        raise ValueError(f"{path} is not a valid keyframe manifest: {'; '.join(problems)}. Delete it (finished "
                         f"keyframes are then run again) or restore it")
    return data
