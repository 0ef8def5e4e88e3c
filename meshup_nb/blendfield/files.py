"""Field files: safetensors with the control sets and JSON metadata, refused on load for another mesh,
model or concept count."""
from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from meshup_nb.fileio import atomic_path, read_safetensors

from .field import BernsteinField, BlendFieldError

FIELD_FORMAT = "meshup_nb.blendfield"
FIELD_VERSION = "1"


# ------------------------------------------------------------------------------------- files
def geometry_hash(vertices, faces) -> str:
    """sha256 of a mesh's geometry as a field depends on it: vertex positions (float64) and faces (int64)."""
    def plain(a, dtype):
        a = a.detach().cpu().numpy() if isinstance(a, torch.Tensor) else a
        return np.ascontiguousarray(a, dtype=dtype).tobytes()

    h = hashlib.sha256(plain(vertices, np.float64))
    h.update(plain(faces, np.int64))
    return h.hexdigest()


_REQUIRED_META = ("concepts", "geometry_hash", "model", "model_fingerprint")


def save_field(path: str | os.PathLike, field: BernsteinField, meta: Mapping[str, Any]) -> Path:
    """Write ``field`` to ``path`` (safetensors, atomically) with JSON metadata.

    meta : must hold ``concepts`` (one entry per concept: names, prompts or records), ``geometry_hash``
        (:func:`geometry_hash` of the source mesh), ``model`` and ``model_fingerprint``
        (``tokens.model_fingerprint``); more JSON-serialisable keys are kept. The field's own shape
        (n_concepts, degree, full, n_faces) is recorded from the field itself. Returns the path.
    """
    from safetensors.torch import save_file

    if not isinstance(field, BernsteinField):
        raise TypeError(f"save_field saves a BernsteinField, got {type(field).__name__}")
    missing = [k for k in _REQUIRED_META if k not in meta]
    if missing:
        raise BlendFieldError(f"save_field: meta lacks {missing}; give {list(_REQUIRED_META)} so a load can check "
                              f"the mesh, the model and the concepts")
    concepts = list(meta["concepts"])
    if len(concepts) != field.n_concepts:
        raise BlendFieldError(f"save_field: meta names {len(concepts)} concepts {concepts} for a field over "
                              f"{field.n_concepts}; give one entry per concept")
    shape = dict(n_concepts=field.n_concepts, degree=field.degree, full=field.full, n_faces=field.n_faces)
    try:
        text = json.dumps(dict(meta), sort_keys=True)
    except TypeError as exc:
        raise BlendFieldError(f"save_field: meta must be JSON-serialisable ({exc})") from exc
    header = dict(format=FIELD_FORMAT, version=FIELD_VERSION, field=json.dumps(shape), meta=text)
    path = Path(path)
    with atomic_path(path) as tmp:
        save_file({"control": field.control.detach().cpu().contiguous()}, str(tmp), metadata=header)
    return path


def load_field(path: str | os.PathLike, *, n_concepts: int | None = None, n_faces: int | None = None,
               geometry_hash: str | None = None, model: str | None = None, model_fingerprint: str | None = None,
               device=None, dtype: torch.dtype | None = None) -> tuple[BernsteinField, dict]:
    """(field, meta) from :func:`save_field`'s file. Each of n_concepts, n_faces, geometry_hash and
    model_fingerprint that is given must match the file's (``model``, the current model's name,
    only goes into the message); BlendFieldError names both sides otherwise. meta holds the saved
    keys plus n_concepts, degree, full and n_faces. dtype: the saved one unless given."""
    tensors, header = read_safetensors(path, FIELD_FORMAT, FIELD_VERSION, "blend field")
    try:
        shape, meta = json.loads(header["field"]), json.loads(header["meta"])
        control = tensors["control"]
        k, F = int(shape["n_concepts"]), int(shape["n_faces"])
        degree, full = int(shape["degree"]), bool(shape["full"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{path} is a damaged blend field file ({type(exc).__name__}: {exc}); save it again") from exc
    names = ", ".join(str(c) for c in meta.get("concepts", []))
    if n_concepts is not None and n_concepts != k:
        raise BlendFieldError(f"{path} is a field over {k} concepts ({names}), but {n_concepts} are given; give "
                              f"the same {k} concepts in the same order, or train a field for these")
    theirs_mesh = f"{F} faces, geometry {str(meta.get('geometry_hash'))[:12]}"
    if (n_faces is not None and n_faces != F) or (geometry_hash is not None and geometry_hash != meta.get("geometry_hash")):
        mine = f"{n_faces if n_faces is not None else '?'} faces, geometry {(geometry_hash or '?')[:12]}"
        raise BlendFieldError(f"{path} was trained on another mesh ({theirs_mesh}) than this one ({mine}); load the "
                              f"mesh it was trained on, or train a field on this one")
    if model_fingerprint is not None and model_fingerprint != meta.get("model_fingerprint"):
        raise BlendFieldError(f"{path} was trained with model {meta.get('model')!r} (fingerprint "
                              f"{meta.get('model_fingerprint')}), but this one is {model!r} (fingerprint "
                              f"{model_fingerprint}); load that model, or train a field with this one")
    field = BernsteinField(k, degree, F, full=full, device=device, dtype=dtype or control.dtype)
    if tuple(control.shape) != tuple(field.control.shape):
        raise ValueError(f"{path} is a damaged blend field file: control sets of shape {tuple(control.shape)} for "
                         f"{k} concepts, degree {degree}, {F} faces (expected {tuple(field.control.shape)}); save it again")
    with torch.no_grad():
        field.control.copy_(control)
    return field, dict(meta, **shape)
