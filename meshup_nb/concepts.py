"""Concepts a mesh is deformed towards: text now; images and meshes become text tokens.

A concept is what a target branch of Blended Score Distillation is conditioned on. An image
concept (textual inversion) and a mesh concept (DreamBooth-LoRA) both end up as a prompt holding a
learned token, so the Deformer only ever sees prompts plus, for mesh concepts, adapters to load.
Weights are not part of a concept: the same concepts are blended at many weights (keyframes).
"""
from __future__ import annotations

import hashlib
import json
import os
import re
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from meshup_nb.names import check_name, inside, is_plain, shorten

__all__ = [
    "read_vertex_ids",
    "write_vertex_ids",
    "Concept",
    "ConceptArtifactError",
    "as_concepts",
    "control_ids",
    "check_prompt",
    "concept_records",
    "image_concept",
    "load_concept",
    "mesh_concept",
    "prepare_concepts",
]


# "file": the vertex order of the mesh file, as Blender or MeshLab number it (UV seams and
# duplicates give one position several ids); "geometry": the welded vertices meshup_nb works on.
VERTEX_NUMBERINGS = ("file", "geometry")
_TXT_HEADER = "# meshup-nb control vertices, numbering: "


def read_control_file(path: str | os.PathLike) -> tuple[np.ndarray, str | None]:
    """Control-vertex ids and the numbering the file states ("file", "geometry", or None when it
    states none): ``.txt`` whitespace/comma separated ids, ``#`` lines are comments and
    ``# meshup-nb control vertices, numbering: NAME`` states it; ``.json`` a list, or
    ``{"numbering": NAME, "ids": [...]}``; ``.npy`` an int array, or one int field named NAME.
    Suffixes in any case; text in UTF-8 with or without a byte-order mark.
    """
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"vertex id file {p} is a directory; give a .txt, .json or .npy file")
    if not p.is_file():
        raise FileNotFoundError(f"vertex id file {p} does not exist")
    numbering = None
    suffix = p.suffix.lower()
    if suffix == ".npy":
        try:
            ids = np.load(p)
        except Exception as exc:  # numpy raises ValueError, EOFError, UnpicklingError ... for a damaged file
            raise ValueError(f"vertex id file {p} is not a readable .npy array ({type(exc).__name__}: {exc})") from exc
        if not isinstance(ids, np.ndarray):
            raise ValueError(f"vertex id file {p} holds {type(ids).__name__}, not an array of ids")
        if ids.dtype.names is not None:
            if len(ids.dtype.names) != 1 or ids.dtype.names[0] not in VERTEX_NUMBERINGS:
                raise ValueError(f"vertex id file {p} has fields {ids.dtype.names}; expected one of {VERTEX_NUMBERINGS}")
            numbering = ids.dtype.names[0]
            ids = ids[numbering]
    elif suffix == ".json":
        try:
            data = json.loads(p.read_text(encoding="utf-8-sig"))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ValueError(f"vertex id file {p} is not valid JSON ({exc})") from exc
        if isinstance(data, dict):
            if set(data) != {"numbering", "ids"}:
                raise ValueError(f"vertex id file {p} must hold a list of ids or {{\"numbering\": ..., \"ids\": [...]}}, "
                                 f"got keys {sorted(data)}")
            numbering, data = data["numbering"], data["ids"]
        if not isinstance(data, list) or not all(isinstance(i, int) and not isinstance(i, bool) for i in data):
            raise ValueError(f"vertex id file {p} must hold a flat list of integer ids, got {str(data)[:60]}")
        ids = np.asarray(data, dtype=object)
    else:
        lines = p.read_text(encoding="utf-8-sig").splitlines()
        for line in lines:
            if line.startswith(_TXT_HEADER):
                numbering = line[len(_TXT_HEADER):].strip()
        words = " ".join(line for line in lines if not line.lstrip().startswith("#")).replace(",", " ").split()
        try:
            ids = np.asarray([int(w) for w in words], dtype=object)
        except ValueError as exc:
            raise ValueError(f"vertex id file {p} must hold integer vertex ids: {exc}") from exc
    if numbering is not None and numbering not in VERTEX_NUMBERINGS:
        raise ValueError(f"vertex id file {p} states numbering {numbering!r}; expected one of {VERTEX_NUMBERINGS}")
    if ids.size and ids.dtype != object and not np.issubdtype(ids.dtype, np.integer):
        raise ValueError(f"vertex id file {p} holds {ids.dtype} values; vertex ids are integers")
    big = [int(i) for i in ids.ravel() if not -2**63 <= int(i) < 2**63]
    if big:
        raise ValueError(f"vertex id file {p} holds ids {big[:3]} too large to be vertex ids")
    return ids.astype(np.int64).ravel(), numbering


def read_vertex_ids(path: str | os.PathLike) -> np.ndarray:
    """(K,) int64 control-vertex ids from a file (see :func:`read_control_file`), numbering aside."""
    return read_control_file(path)[0]


def write_vertex_ids(path: str | os.PathLike, ids, numbering: str | None = None) -> Path:
    """Write vertex ids as .txt (one per line), .json or .npy, chosen by the suffix, stating
    ``numbering`` ("file" | "geometry") in the file when given."""
    p = Path(path)
    ids = np.asarray(ids, dtype=np.int64).ravel()
    if numbering is not None and numbering not in VERTEX_NUMBERINGS:
        raise ValueError(f"numbering must be one of {VERTEX_NUMBERINGS} or None, got {numbering!r}")
    if p.suffix not in (".npy", ".json", ".txt", ""):
        raise ValueError(f"cannot write vertex ids to {p}: use a .txt, .json or .npy file name")
    p.parent.mkdir(parents=True, exist_ok=True)
    if p.suffix == ".npy":
        np.save(p, ids if numbering is None else ids.astype([(numbering, np.int64)]))
    elif p.suffix == ".json":
        data = ids.tolist() if numbering is None else {"numbering": numbering, "ids": ids.tolist()}
        p.write_text(json.dumps(data) + "\n")
    else:
        header = "" if numbering is None else f"{_TXT_HEADER}{numbering}\n"
        p.write_text(header + "".join(f"{i}\n" for i in ids))
    return p


_ARTIFACT = {"image": "embedding", "mesh": "LoRA adapter"}


class ConceptArtifactError(ValueError):
    """A learned concept's artifact file is missing, changed, or belongs to another base model."""


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _artifact_key(artifact) -> str:
    """sha256 of a learned artifact's content (tensors and identity, training losses aside), the same
    in every process: a saved file's own sha256 is not, as safetensors writes its metadata in hash order."""
    import dataclasses

    import torch

    h = hashlib.sha256()
    for f in dataclasses.fields(artifact):
        if f.name == "losses":
            continue
        value = getattr(artifact, f.name)
        items = sorted(value.items()) if isinstance(value, dict) else [("", value)]
        h.update(f.name.encode())
        for key, v in items:
            h.update(key.encode())
            h.update(v.detach().float().cpu().numpy().tobytes() if isinstance(v, torch.Tensor) else repr(v).encode())
    return h.hexdigest()


def control_ids(value, what: str = "control", n_vertices: int | None = None) -> np.ndarray:
    """(K,) sorted unique int64 vertex ids of a control selection, for ``Concept.control`` and the
    ``control={concept: ...}`` arguments: integer ids (a list, range, set, array or tensor; floats
    only when whole), or a boolean mask with one entry per vertex (its True ones). ValueError /
    TypeError naming ``what`` otherwise: fractional or non-finite ids, strings, a mask of another
    length (when ``n_vertices`` is known), nothing selected."""
    if isinstance(value, (set, frozenset)):
        value = sorted(value)
    if isinstance(value, (str, bytes, dict)):
        raise TypeError(f"{what} must be vertex ids (a list or array of ints) or a boolean mask, got a "
                        f"{type(value).__name__}")
    try:
        arr = np.asarray(value.detach().cpu() if hasattr(value, "detach") else value)
    except (TypeError, ValueError) as exc:  # ragged lists
        raise TypeError(f"{what} must be vertex ids or a boolean mask ({exc})") from exc
    if arr.dtype == bool:
        if arr.ndim != 1 or (n_vertices is not None and len(arr) != n_vertices):
            expected = f"{n_vertices} (one per vertex)" if n_vertices is not None else "one per vertex"
            raise ValueError(f"{what}: a boolean mask needs the shape ({expected},), got {arr.shape}")
        arr = np.flatnonzero(arr)
    elif arr.size and not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)):
        raise TypeError(f"{what} must be integer vertex ids or a boolean mask, got {arr.dtype} values "
                        f"{arr.ravel()[:3].tolist()}")
    elif arr.size and np.issubdtype(arr.dtype, np.floating):
        flat = arr.ravel()
        fractional = flat[~np.isfinite(flat) | (flat != np.round(flat))]
        if fractional.size:
            raise ValueError(f"{what}: vertex ids must be whole numbers, got {fractional[:5].tolist()}; "
                             f"pass ints (or a boolean mask, one entry per vertex)")
    ids = np.unique(arr.astype(np.int64).ravel())
    if ids.size == 0:
        raise ValueError(f"{what}: the control vertex set is empty; pass None for a global concept")
    return ids


@dataclass
class Concept:
    """One target of the blend.

    prompt : the text the target branch is conditioned on ("a cube", "a <concept0>").
    control : (K,) int vertex ids where this concept should appear (None: everywhere).
    kind : "text" | "image" | "mesh" (how the prompt's token was obtained).
    name : short label for plots and file names.
    """

    prompt: str
    control: np.ndarray | None = None
    kind: str = "text"
    name: str = ""
    extras: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.prompt, str) or not self.prompt.strip():
            shown = shorten(self.prompt) if isinstance(self.prompt, str) else f"a {type(self.prompt).__name__}"
            raise ValueError(f"a concept needs a non-empty prompt, got {shown}; give words such as 'a cube'")
        if self.kind not in ("text", "image", "mesh"):
            raise ValueError(f"concept kind must be 'text', 'image' or 'mesh', got {self.kind!r}")
        if self.control is not None:
            self.control = control_ids(self.control, f"concept {shorten(self.prompt)} control")
        if not self.name and self.kind != "text":  # the token, "<concept0>" -> "concept0"
            token = self.artifact.token if self.artifact is not None else next(iter(_TOKEN.findall(self.prompt)), "")
            self.name = token.strip("<>")
        if not self.name:
            self.name = self.prompt.removeprefix("a ").removeprefix("an ")
        if self.kind != "text":
            # a learned concept's name labels its artifact in manifests and caches, so never a path
            check_name(self.name, f"{self.kind} concept name")

    @property
    def localized(self) -> bool:
        return self.control is not None

    # ---- one serialisation for manifests, checkpoints, config.json and the CLI -----------------
    @property
    def artifact(self):
        """The learned artifact (LearnedEmbedding of an image concept, LoRAAdapter of a mesh
        concept) or None for a text concept."""
        return self.extras.get("embedding", self.extras.get("lora"))

    def _has_file(self) -> bool:
        """Whether the learned artifact's recorded file still holds the recorded content."""
        path = self.extras.get("path")
        return path is not None and Path(path).is_file() and _sha256(Path(path)) == self.extras.get("sha256")

    def save_artifact(self, folder: str | os.PathLike) -> Concept:
        """This concept with its learned artifact on file: itself when it is a text concept or its
        file (``extras["path"]``) still holds the recorded content; otherwise a copy recording the
        file the artifact is saved to in ``folder``, ``concept_<kind>_<hash of its content>.safetensors``,
        so two concepts never share a file unless they hold the same artifact. A file of that name
        already holding this artifact is kept as it is, so records written earlier stay true."""
        artifact = self.artifact
        if artifact is None or self._has_file():
            return self
        path = inside(folder, f"concept_{self.kind}_{_artifact_key(artifact)[:16]}.safetensors")
        try:
            same = path.is_file() and _artifact_key(type(artifact).load(path)) == _artifact_key(artifact)
        except ValueError:  # a damaged file of that name is written again
            same = False
        if not same:
            artifact.save(path)
        return replace(self, extras={**self.extras, "path": str(path), "sha256": _sha256(path)})

    def to_dict(self, folder: str | os.PathLike | None = None) -> dict:
        """A JSON-able dict that :meth:`from_dict` turns back into this concept; it writes nothing.

        A learned concept's artifact is referenced by file, sha256 and the base model's identity
        (name and fingerprint), never copied into the dict: its file is the one it was saved to or
        loaded from (``extras["path"]``, see :meth:`save_artifact`), which must still hold the
        recorded content (ValueError otherwise). A path inside ``folder`` is stored relative to it,
        so the folder can move."""
        data = dict(prompt=self.prompt, kind=self.kind, name=self.name,
                    control=None if self.control is None else self.control.tolist())
        artifact = self.artifact
        if artifact is None:
            return data
        if not self._has_file():
            raise ValueError(f"concept {self.name!r}: its learned {_ARTIFACT[self.kind]} has no file yet (or its "
                             f"file changed); save it first: concept = concept.save_artifact(folder)")
        path = Path(self.extras["path"])
        if folder is not None and path.resolve().is_relative_to(Path(folder).resolve()):
            stored = str(path.resolve().relative_to(Path(folder).resolve()))
        else:
            stored = str(path.resolve())
        # token: the one the prompt holds now (a taken slot may have moved it from the file's own)
        data["artifact"] = dict(path=stored, sha256=self.extras["sha256"], model=artifact.model,
                                fingerprint=artifact.fingerprint, token=artifact.token)
        return data

    @classmethod
    def from_dict(cls, data: dict, denoiser=None, folder: str | os.PathLike | None = None) -> Concept:
        """The concept :meth:`to_dict` wrote. A learned concept's artifact is read from its file
        (relative paths against ``folder``), checked against the recorded sha256 and installed into
        ``denoiser``; ConceptArtifactError when the file is missing, changed, or belongs to another
        model than ``denoiser``."""
        if not isinstance(data, dict) or not isinstance(data.get("prompt"), str):
            raise ValueError(f"a concept record needs at least a 'prompt' string, got {data!r}")
        unknown = set(data) - {"prompt", "kind", "name", "control", "artifact"}
        if unknown:
            raise ValueError(f"concept record {data.get('prompt')!r} has unknown keys {sorted(unknown)}")
        control = data.get("control")
        try:
            control = None if control is None else np.asarray(control, dtype=np.int64)
        except (TypeError, ValueError, OverflowError) as exc:
            raise ValueError(f"concept {data['prompt']!r}: control must be a list of vertex ids ({exc})") from exc
        kind, name, record = data.get("kind", "text"), data.get("name", ""), data.get("artifact")
        if kind != "text" and isinstance(name, str) and name.startswith("<") and name.endswith(">"):
            name = name[1:-1]  # records written before names had to be plain took the token, "<concept0>"
        if record is None:
            if kind != "text":
                raise ConceptArtifactError(
                    f"concept {name or data['prompt']!r} is a learned {kind} concept but the record names no "
                    f"artifact file (written by an older meshup_nb?); pass the concept object itself, or learn it again")
            return cls(prompt=data["prompt"], control=control, kind=kind, name=name)
        if not isinstance(record, dict) or not {"path", "sha256"} <= set(record):
            raise ValueError(f"concept {name!r}: artifact must be {{'path', 'sha256', 'model', 'fingerprint'}}, got {record!r}")
        path = Path(record["path"])
        if not path.is_absolute() and folder is not None:
            path = Path(folder) / path
        what = f"concept {name!r}: learned {_ARTIFACT.get(kind, 'artifact')} {path}"
        if not path.is_file():
            raise ConceptArtifactError(f"{what} is missing; restore the file, or learn the concept again")
        digest = _sha256(path)
        if digest != record["sha256"]:
            raise ConceptArtifactError(f"{what} changed since it was recorded (sha256 {digest[:12]}..., recorded "
                                       f"{str(record['sha256'])[:12]}...); restore the original file or start a new run")
        if denoiser is not None and "fingerprint" in record:
            from meshup_nb.tokens import model_fingerprint

            mine = model_fingerprint(denoiser)
            if record["fingerprint"] != mine:
                raise ConceptArtifactError(
                    f"{what} was learned on model {record.get('model')!r} (fingerprint {record['fingerprint']}), "
                    f"not on this denoiser {denoiser.name!r} (fingerprint {mine}); use that model, or learn it again")
        if kind == "image":
            from meshup_nb.inversion import LearnedEmbedding

            extras = {"embedding": LearnedEmbedding.load(path)}
        elif kind == "mesh":
            from meshup_nb.lora import LoRAAdapter

            extras = {"lora": LoRAAdapter.load(path)}
        else:
            raise ValueError(f"concept {name!r}: a {kind!r} concept has no learned artifact")
        extras.update(path=str(path), sha256=digest)
        loaded = extras.get("embedding", extras.get("lora"))
        prompt = data["prompt"].replace(record.get("token") or loaded.token, loaded.token)
        concept = cls(prompt=prompt, control=control, kind=kind, name=name, extras=extras)
        return prepare_concepts(denoiser, [concept])[0] if denoiser is not None else concept

    def check_control(self, n_vertices: int) -> None:
        if self.control is not None and (self.control.min() < 0 or self.control.max() >= n_vertices):
            bad = self.control[(self.control < 0) | (self.control >= n_vertices)]
            raise ValueError(
                f"concept {self.prompt!r}: control vertex ids {bad[:5].tolist()} are out of range for a "
                f"mesh with {n_vertices} vertices (valid ids are 0..{n_vertices - 1})"
            )


def as_concepts(items) -> list[Concept]:
    """Accept Concept objects or plain prompt strings. Two learned concepts may not share a name:
    the name labels their artifacts in manifests and caches."""
    if isinstance(items, (str, Concept)):
        items = [items]
    if items is None or not hasattr(items, "__iter__"):
        raise ValueError(f"concepts must be a prompt, a Concept or a list of them, got {type(items).__name__}")
    items = list(items)
    bad = [c for c in items if not isinstance(c, (str, Concept))]
    if bad:
        raise ValueError(f"concepts must be prompt strings or Concept objects, got {type(bad[0]).__name__} "
                         f"{shorten(repr(bad[0]))}")
    concepts = [c if isinstance(c, Concept) else Concept(c) for c in items]
    if not concepts:
        raise ValueError("at least one concept is needed")
    learned = [c.name for c in concepts if c.kind != "text"]
    twice = sorted({n for n in learned if learned.count(n) > 1})
    if twice:
        raise ValueError(f"learned concepts {twice} are given more than once; give each learned concept a "
                         f"distinct name (name=...)")
    return concepts


def concept_records(concepts, folder: str | os.PathLike | None = None) -> list[dict]:
    """:meth:`Concept.to_dict` of each concept, for manifests, checkpoints and config.json: a learned
    artifact without a file is saved into ``folder`` first (:meth:`Concept.save_artifact`; no
    folder: ValueError). The concepts themselves are left as they are."""
    return [(c if folder is None else c.save_artifact(folder)).to_dict(folder) for c in concepts]


# ---- learned concepts ----------------------------------------------------------------------------
def image_concept(denoiser, images, *, name: str = "", control=None, config=None, token: str | None = None,
                  callbacks=(), progress: bool = True) -> Concept:
    """An image target: textual inversion of ``images`` into a new token of ``denoiser``.

    images : anything meshup_nb.inversion.prepare_images takes (paths, arrays, tensors; RGB/RGBA).
    config : an InversionConfig. The token is installed in ``denoiser`` on return;
    ``concept.extras["embedding"]`` is the LearnedEmbedding (``.save(path)`` to keep it).
    """
    from meshup_nb.inversion import invert_images

    if name:
        check_name(name, "image concept name")  # before anything is learned
    emb = invert_images(denoiser, images, name=name, token=token, config=config, callbacks=callbacks, progress=progress)
    return Concept(prompt=emb.prompt, control=control, kind="image", name=name, extras={"embedding": emb})


def mesh_concept(denoiser, mesh, *, name: str = "", control=None, config=None, token: str | None = None, prior=None,
                 callbacks=(), progress: bool = True) -> Concept:
    """A mesh target: DreamBooth-LoRA on renders of ``mesh`` (Mesh, path or (V, F)) with a rare token.

    config : a LoRAConfig; prior : class images or a class Mesh for ``config.prior_prompt``.
    ``concept.extras["lora"]`` is the LoRAAdapter (attached to ``denoiser``'s UNet, disabled until a
    Deformer step uses it; ``.save(path)`` to keep it).
    """
    from meshup_nb.lora import fit_mesh_lora

    if name:
        check_name(name, "mesh concept name")  # before anything is learned
    adapter = fit_mesh_lora(denoiser, mesh, config=config, token=token, prior=prior, callbacks=callbacks,
                            progress=progress)
    return Concept(prompt=adapter.prompt, control=control, kind="mesh", name=name, extras={"lora": adapter})


def load_concept(denoiser, path, *, name: str = "", control=None) -> Concept:
    """A concept from a saved embedding (image concept) or adapter (mesh concept) file, installed
    into ``denoiser``; a file learned on another base model raises ModelMismatchError."""
    from safetensors import safe_open

    from meshup_nb.inversion import FILE_FORMAT as EMBEDDING_FORMAT
    from meshup_nb.inversion import LearnedEmbedding, install_embedding
    from meshup_nb.lora import FILE_FORMAT as LORA_FORMAT
    from meshup_nb.lora import LoRAAdapter, attach_adapter

    try:
        with safe_open(str(path), framework="pt") as f:
            file_format = (f.metadata() or {}).get("format")
    except Exception as exc:  # safetensors raises several types for a missing or damaged file
        raise ValueError(f"cannot read concept file {path}: {exc}") from exc
    if name:
        check_name(name, "concept name")
    if file_format == EMBEDDING_FORMAT:
        emb = install_embedding(denoiser, LearnedEmbedding.load(path))
        # the file's own name when it is a plain one (files written before the rule may hold any)
        stored = emb.name if is_plain(emb.name) else ""
        return Concept(prompt=emb.prompt, control=control, kind="image", name=name or stored,
                       extras={"embedding": emb, "path": str(path), "sha256": _sha256(Path(path))})
    if file_format == LORA_FORMAT:
        adapter = attach_adapter(denoiser, LoRAAdapter.load(path))
        return Concept(prompt=adapter.prompt, control=control, kind="mesh", name=name,
                       extras={"lora": adapter, "path": str(path), "sha256": _sha256(Path(path))})
    raise ValueError(f"{path} is neither a meshup_nb embedding nor a LoRA adapter file (format {file_format!r})")


_TOKEN = re.compile(r"<[a-z0-9_\-]+>")  # how learned tokens are spelled ("<concept0>", "<my-mug>")


def check_prompt(denoiser, prompt: str) -> None:
    """ValueError unless ``denoiser`` can condition on ``prompt``: every ``<token>`` in it must be
    installed on this denoiser (a learned concept's), and on the bundled model the prompt must hold
    a vocabulary word besides the filler ("a", "an", "3d", "rendering", ","), since its tokenizer
    drops everything else and such a prompt would silently run as the empty one. Unknown words
    fail in the encoding that follows."""
    tok = denoiser.text_encoder.tokenizer
    installed = set(denoiser.tokens)
    if hasattr(tok, "get_added_vocab"):  # tokens added to a Hugging Face tokenizer by other means
        installed |= set(tok.get_added_vocab())
    unlearned = [t for t in dict.fromkeys(_TOKEN.findall(prompt.lower())) if t not in installed]
    if unlearned:
        raise ValueError(
            f"prompt {shorten(prompt)} uses the token(s) {unlearned}, which no concept learned on this denoiser "
            f"holds; learn the concept first (--image-concept / --mesh-concept, image_concept / mesh_concept), "
            f"load it (load_concept), or remove the token")
    if hasattr(tok, "words") and hasattr(tok, "reserved_tokens"):  # the bundled model's word tokenizer
        from meshup_nb.models.tiny.text import FILLER, PAD

        if not [w for w in tok.words(prompt) if w not in FILLER]:
            known = [w for w in tok.vocabulary if w not in (PAD, *FILLER, *tok.reserved_tokens)]
            raise ValueError(
                f"prompt {shorten(prompt)} holds no word the bundled model knows besides filler "
                f"({', '.join(FILLER)}), so it would run as the empty prompt; use words of its vocabulary "
                f"({', '.join(known)}), e.g. 'a cube'")
    denoiser.encode([prompt])


def prepare_concepts(denoiser, concepts: list[Concept]) -> list[Concept]:
    """Install the learned tokens and attach the adapters of ``concepts`` to ``denoiser`` (idempotent);
    returns the concepts, with prompts updated where a token had to move to a free slot, after
    :func:`check_prompt` of each."""
    from meshup_nb.inversion import install_embedding
    from meshup_nb.lora import attach_adapter

    out = []
    for c in concepts:
        if "embedding" in c.extras:
            emb = install_embedding(denoiser, c.extras["embedding"])
            if emb.token != c.extras["embedding"].token:
                c = replace(c, prompt=c.prompt.replace(c.extras["embedding"].token, emb.token),
                            extras={**c.extras, "embedding": emb})
        if "lora" in c.extras:
            adapter = attach_adapter(denoiser, c.extras["lora"])
            if adapter.token != c.extras["lora"].token:
                c = replace(c, prompt=c.prompt.replace(c.extras["lora"].token, adapter.token),
                            extras={**c.extras, "lora": adapter})
        out.append(c)
    for c in out:  # after installing, so a concept may use another's token
        check_prompt(denoiser, c.prompt)
    return out
