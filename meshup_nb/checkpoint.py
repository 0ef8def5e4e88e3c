"""Checkpoints of a Deformer: what a resume needs, written atomically, read back with checks.

A checkpoint is one ``torch.save`` dict (a zip file): J (a blend field's at its default weights,
beside its control sets under ``field``), the Adam state, the weight schedule's state, V_R (the
Localizer's accumulator), the RNG, the step and history, the config tree (``DeformConfig.to_dict``; the flat
dicts written before the config had sections are read too), the concepts (``Concept.to_dict``:
learned artifacts by file, sha256 and base model, saved beside the checkpoint when they have no
file yet), the weights, the source mesh, and what the run ran on: the denoiser's name and
fingerprint, its dtype and the source LoRA's digest, which ``resume`` refuses to change.

``read`` verifies before anything is used: the zip's CRC32 of every member (``torch.load`` does not
check them, so flipped bytes would land in J), the keys and types, J finite and plausible, the step
against the history, the weights, the RNG state and the config.
"""
from __future__ import annotations

import hashlib
import os
import zipfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from meshup_nb.concepts import Concept, ConceptArtifactError, concept_records
from meshup_nb.config import ConfigError, flat_dict, to_dict
from meshup_nb.deform_config import DeformConfig
from meshup_nb.fileio import atomic_path
from meshup_nb.guidance.bsd import validate_weights
from meshup_nb.mesh import Mesh

__all__ = ["CHECKPOINT_VERSION", "CheckpointError", "state_dict", "save", "load_state", "read", "resume",
           "differences", "setup_differences", "adapter_digest"]

CHECKPOINT_VERSION = 2  # 2: the config is the nested tree; 1: the flat config (still read)
READABLE_VERSIONS = (1, 2)
REQUIRED_KEYS = ("version", "J", "optimizer", "roi", "generator", "step", "history", "config", "concepts", "weights",
                 "mesh")
# |J| entries above this are not a deformation a run reaches (J starts at I and the regulariser pulls
# it back; a 1000x local stretch renders as a spike): a damaged or hand-edited file
J_PLAUSIBLE = 1e3
_DAMAGED = "delete it to start over, or resume from an earlier copy"


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be read or does not belong to this run."""


def state_dict(deformer, folder: str | os.PathLike | None = None) -> dict:
    """Everything ``resume`` needs to continue ``deformer`` bit for bit (learned concepts' artifacts
    without a file are saved into ``folder``)."""
    rngs = deformer.rngs.state_dict()
    field = dict(control=deformer.param.control.detach().cpu().clone()) if deformer.is_field else None
    return dict(
        version=CHECKPOINT_VERSION,
        J=deformer.jacobians().detach().cpu().clone(),
        field=field,  # absent from older checkpoints, None for a plain run
        schedule=deformer.schedule.state_dict(),  # absent from older checkpoints
        optimizer=deformer.optimizer.state_dict(),
        roi=deformer.localizer.state_dict(),
        generator=rngs["primary"],
        generators=rngs["named"],  # the named streams (meshup_nb.rng); absent from older checkpoints
        step=deformer.step_count,
        history=list(deformer.history),
        config=deformer.config.to_dict(),
        concepts=concept_records(deformer.concepts, folder),
        weights=list(deformer.weights),
        # painted runs: (N, n) float32 (weights then their means); absent from older checkpoints
        weight_maps=None if deformer.weight_maps is None else deformer.weight_maps.cpu().numpy(),
        mesh=dict(vertices=deformer.source.vertices, faces=deformer.source.faces, path=deformer.source.source),
        **setup_record(deformer.denoiser, deformer.source_lora),
    )


def adapter_digest(adapter) -> str:
    """sha256 of what a LoRA adapter does (its weights, token embedding, rank, alpha, targets and
    base model), not of the name or token it runs under, which attaching may change."""
    h = hashlib.sha256()
    for key in sorted(adapter.weights):
        h.update(key.encode())
        h.update(adapter.weights[key].detach().float().cpu().numpy().tobytes())
    h.update(adapter.token_embedding.detach().float().cpu().numpy().tobytes())
    h.update(repr((adapter.rank, float(adapter.alpha), tuple(adapter.target_modules), adapter.fingerprint)).encode())
    return h.hexdigest()


def setup_record(denoiser, source_lora) -> dict:
    """What a run ran on, as checkpoints and config.json record it: the model's name and
    fingerprint, its dtype, and the source LoRA's digest (None without one)."""
    from meshup_nb.registry import dtype_name
    from meshup_nb.tokens import model_fingerprint

    return dict(denoiser=denoiser.name, model_fingerprint=model_fingerprint(denoiser), dtype=dtype_name(denoiser.dtype),
                source_lora=None if source_lora is None else adapter_digest(source_lora))


def setup_differences(state: dict, denoiser, source_lora) -> list[str]:
    """How ``denoiser`` and ``source_lora`` differ from the model, dtype and source LoRA that
    ``state`` (a checkpoint) records, one line each; what an old checkpoint does not record is
    not compared."""
    mine = setup_record(denoiser, source_lora)
    out = []
    if "model_fingerprint" in state and state["model_fingerprint"] != mine["model_fingerprint"]:
        out.append(f"model {mine['denoiser']!r} (fingerprint {mine['model_fingerprint']}; checkpoint: "
                   f"{state.get('denoiser')!r}, fingerprint {state['model_fingerprint']})")
    if "dtype" in state and state["dtype"] != mine["dtype"]:
        out.append(f"dtype {mine['dtype']} (checkpoint: {state['dtype']})")
    if "source_lora" in state and state["source_lora"] != mine["source_lora"]:
        def shown(digest):
            return "none" if digest is None else f"sha256 {digest[:12]}..."
        out.append(f"source LoRA {shown(mine['source_lora'])} (checkpoint: {shown(state['source_lora'])})")
    return out


def save(deformer, path: str | os.PathLike, state: dict | None = None) -> Path:
    """Write ``state`` (default ``state_dict(deformer)``) to ``path`` atomically (write beside it,
    then rename): a failed write (full disk) leaves the old checkpoint and no temporary file, and
    raises OSError naming the file."""
    path = Path(path)
    state = state_dict(deformer, path.parent) if state is None else state
    field = state.get("field")
    if not torch.isfinite(state["J"]).all() or (field is not None and not torch.isfinite(field["control"]).all()):
        raise ValueError(f"the run diverged: J is not finite at step {state['step']}; not saving it over {path}. "
                         f"Lower lr or guidance.guidance_scale, or raise reg_weight")
    try:
        with atomic_path(path) as tmp:
            torch.save(state, tmp)
    except OSError as exc:
        raise OSError(exc.errno, f"could not write checkpoint {path}: {exc.strerror or exc}") from exc
    except RuntimeError as exc:  # torch's zip writer reports a failed write (ENOSPC) as "enforce fail"
        raise OSError(f"could not write checkpoint {path} ({exc}); is the disk full?") from exc
    return path


def load_state(deformer, state: dict) -> None:
    """Put a checkpoint's optimisation state into a Deformer built for the same mesh, concepts and
    parameterisation (a plain run's J, or a blend field of the same degree)."""
    needs = (deformer.param.n_faces, 3, 3)
    if tuple(state["J"].shape) != needs:
        raise CheckpointError(f"checkpoint Jacobians have shape {tuple(state['J'].shape)}, this mesh needs "
                              f"{needs}: the checkpoint belongs to another mesh")
    field = state.get("field")
    if (field is not None) != deformer.is_field:
        theirs, mine = ("a blend field", "a plain run") if field is not None else ("a plain run", "a blend field")
        raise CheckpointError(f"the checkpoint holds {theirs}, this Deformer is {mine} (config field.degree "
                              f"{deformer.config.field.degree}); resume with the checkpoint's own config")
    target = deformer.param.control if field is not None else deformer.J
    saved = field["control"] if field is not None else state["J"]
    if tuple(saved.shape) != tuple(target.shape):
        raise CheckpointError(f"checkpoint field control sets have shape {tuple(saved.shape)}, this field needs "
                              f"{tuple(target.shape)}: it belongs to another field degree or concept count")
    try:
        deformer.optimizer.load_state_dict(state["optimizer"])
        deformer.localizer.load_state_dict(state["roi"])
        deformer.rngs.load_state_dict({"primary": state["generator"], "named": state.get("generators", {})})
        if "schedule" in state:  # after the generators: the schedule's own is one of them
            deformer.schedule.load_state_dict(state["schedule"])
        elif deformer.is_field:
            raise KeyError("schedule")
    except (ValueError, RuntimeError, KeyError, TypeError, IndexError) as exc:
        raise CheckpointError(f"checkpoint optimiser / ROI / RNG / weight schedule state does not fit this run "
                              f"({type(exc).__name__}: {exc}); {_DAMAGED}") from exc
    with torch.no_grad():
        target.copy_(saved.to(target))
    deformer.step_count = int(state["step"])
    deformer.history = list(state["history"])
    deformer.invalidate_vertices()  # solved on demand from the restored J


def _verify_zip(path: Path) -> None:
    """CheckpointError unless every member of the zip matches its CRC32."""
    try:
        with zipfile.ZipFile(path) as zf:
            bad = zf.testzip()
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as exc:
        raise CheckpointError(f"checkpoint {path} is not a checkpoint, or corrupt or truncated ({exc}); {_DAMAGED}") from exc
    except Exception as exc:  # zlib.error and friends from a damaged compressed member
        raise CheckpointError(f"checkpoint {path} is damaged ({type(exc).__name__}: {exc}); {_DAMAGED}") from exc
    if bad is not None:
        raise CheckpointError(f"checkpoint {path} is damaged: {bad} does not match its CRC32, so its bytes changed "
                              f"after it was written (disk or copy error, or an edit); {_DAMAGED}")


def _check(state: dict, path: Path) -> None:
    """Types and values of a loaded checkpoint's entries; CheckpointError with the advice."""
    def bad(what: str, advice: str = _DAMAGED):
        raise CheckpointError(f"checkpoint {path}: {what}; {advice}")

    J = state["J"]
    if not isinstance(J, torch.Tensor) or J.ndim != 3 or tuple(J.shape[1:]) != (3, 3) or not J.is_floating_point():
        bad(f"J must be an (F,3,3) float tensor, got {type(J).__name__} {tuple(getattr(J, 'shape', ()))}")
    nonfinite = int((~torch.isfinite(J)).sum())
    if nonfinite:
        bad(f"J holds {nonfinite} non-finite entries; runs never save such a J, so the file was damaged or edited")
    big = float(J.abs().max()) if J.numel() else 0.0
    if big > J_PLAUSIBLE:
        bad(f"J has an entry of magnitude {big:.4g} (a deformation holds |J| < {J_PLAUSIBLE:g}), so the file was "
            f"damaged or edited")
    field = state.get("field")
    if field is not None:
        control = field.get("control") if isinstance(field, dict) else None
        if not isinstance(control, torch.Tensor) or control.ndim != 4 or tuple(control.shape[1:]) != tuple(J.shape) \
                or not control.is_floating_point():
            bad(f"field must hold (K,F,3,3) float control sets matching J {tuple(J.shape)}, got "
                f"{tuple(getattr(control, 'shape', ()))}")
        if not torch.isfinite(control).all() or float(control.abs().max()) > J_PLAUSIBLE:
            bad(f"field control sets hold non-finite entries or entries above {J_PLAUSIBLE:g}, which no run saves, "
                f"so the file was damaged or edited")
    if not isinstance(state.get("schedule", {}), dict):
        bad(f"schedule must be a weight schedule's state dict, got {type(state['schedule']).__name__}")
    step, history = state["step"], state["history"]
    if not isinstance(history, list) or not all(isinstance(h, dict) for h in history):
        bad(f"history must be a list of per-step records, got {type(history).__name__}")
    if isinstance(step, bool) or not isinstance(step, int) or step < 0 or step != len(history):
        bad(f"step {step!r} does not match its history of {len(history)} steps")
    opt = state["optimizer"]
    if not isinstance(opt, dict) or not {"state", "param_groups"} <= set(opt):
        bad("the optimizer entry is not an Adam state dict")
    named = state.get("generators", {})
    if not isinstance(named, dict):
        bad(f"generators must be a dict of named generator states, got {type(named).__name__}")
    for name, gen in [("the random generator", state["generator"])] + [(f"generator {n!r}", g) for n, g in named.items()]:
        try:
            torch.Generator(device="cpu").set_state(gen)
        except (TypeError, RuntimeError, ValueError) as exc:
            bad(f"{name} state is invalid ({exc})")
    concepts = state["concepts"]
    if not isinstance(concepts, list) or not concepts or not all(isinstance(c, dict) and isinstance(c.get("prompt"), str)
                                                                  for c in concepts):
        bad(f"concepts must be a non-empty list of concept records, got {concepts!r}")
    weights = state["weights"]
    try:
        if not isinstance(weights, (list, tuple)):
            raise ValueError(f"weights must be a list, got {weights!r}")
        validate_weights(weights, len(concepts))
    except (ValueError, TypeError) as exc:
        bad(f"weights are invalid ({exc})")
    mesh = state["mesh"]
    if not isinstance(mesh, dict) or not {"vertices", "faces", "path"} <= set(mesh):
        bad("the mesh entry lacks vertices, faces or path")
    if not isinstance(state["config"], dict):
        bad(f"config must be a dict, got {type(state['config']).__name__}")
    for key in ("denoiser", "model_fingerprint", "dtype", "source_lora"):  # absent from older checkpoints
        value = state.get(key)
        if value is not None and not isinstance(value, str):
            bad(f"{key} must be a string, got {type(value).__name__}")


def read(path: str | os.PathLike) -> dict:
    """The contents of a checkpoint file, verified (see the module docstring): CheckpointError names
    what is wrong and what to do."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}")
    _verify_zip(path)
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # torch raises several types for a damaged zip/pickle
        raise CheckpointError(
            f"checkpoint {path} is corrupt or truncated ({type(exc).__name__}: {exc}); {_DAMAGED}"
        ) from exc
    if not isinstance(state, dict):
        raise CheckpointError(f"{path} is not a meshup_nb checkpoint (it holds a {type(state).__name__}, not a dict)")
    missing = set(REQUIRED_KEYS) - set(state)
    if missing:
        raise CheckpointError(f"{path} is not a complete meshup_nb checkpoint (missing {sorted(missing)}); {_DAMAGED}")
    if state["version"] not in READABLE_VERSIONS:
        raise CheckpointError(f"{path} has checkpoint version {state['version']!r}, this meshup_nb reads versions "
                              f"{', '.join(map(str, READABLE_VERSIONS))}: use the meshup_nb that wrote it, or start over")
    _check(state, path)
    _config(state, path)
    return state


def _config(state: dict, path: Path) -> DeformConfig:
    try:
        return DeformConfig.from_dict(state["config"])
    except ConfigError as exc:
        newer = "not a setting" in str(exc)
        advice = ("it was probably written by a newer meshup_nb: upgrade to resume it, or start over"
                  if newer else _DAMAGED)
        raise CheckpointError(f"checkpoint {path} holds a config this meshup_nb cannot read ({exc}); {advice}") from exc


def resume(
    deformer_cls,
    path: str | os.PathLike,
    *,
    source: Mesh | str | os.PathLike | None = None,
    denoiser=None,
    device: str | torch.device = "cpu",
    source_lora=None,
    concepts: Sequence[Concept] | None = None,
    weight_maps=None,
):
    """Rebuild a ``deformer_cls`` (Deformer) from a checkpoint; see ``Deformer.resume``."""
    from meshup_nb.painted import maps_mismatch

    path = Path(path)
    state = read(path)
    maps = state.get("weight_maps")
    config = _config(state, path)
    is_field = config.field.is_field
    if weight_maps is not None:
        try:
            mismatch = maps_mismatch(weight_maps, maps, state["weights"], len(state["mesh"]["vertices"]),
                                     field=is_field)
        except ValueError as exc:
            raise CheckpointError(f"checkpoint {path}: {exc}") from exc
        if mismatch:
            raise CheckpointError(f"checkpoint {path} was run with other weight maps: {mismatch}; resume with the "
                                  f"run's own maps, or start over")
    m = state["mesh"]
    if source is None:
        if m["path"] and Path(m["path"]).is_file():
            source = Mesh.load(m["path"])
        else:
            source = Mesh.from_arrays(m["vertices"], m["faces"], repair=False)
    mesh = source if isinstance(source, Mesh) else Mesh.load(source)
    if mesh.vertices.shape != np.shape(m["vertices"]) or not np.array_equal(mesh.faces, m["faces"]):
        raise CheckpointError(
            f"checkpoint {path} was written for a mesh with {len(m['vertices'])} vertices / {len(m['faces'])} "
            f"faces, not this one ({mesh.n_vertices} / {mesh.n_faces})"
        )
    moved = np.abs(np.asarray(mesh.vertices, dtype=np.float64) - np.asarray(m["vertices"], dtype=np.float64))
    if moved.max(initial=0.0) > 0.0:
        n = int((moved.max(axis=1) > 0).sum())
        raise CheckpointError(
            f"the source {mesh.source or 'mesh'} changed since checkpoint {path} was written: {n} vertices moved "
            f"(up to {moved.max():.3g}); its Jacobians belong to the old shape. Restore the source, or start "
            f"over without --resume"
        )
    if concepts is None:
        try:
            concepts = [Concept.from_dict(c, folder=path.parent) for c in state["concepts"]]
        except (ConceptArtifactError, ValueError) as exc:
            raise CheckpointError(f"checkpoint {path}: {exc}") from exc
    elif [c.prompt for c in concepts] != [c["prompt"] for c in state["concepts"]]:
        raise CheckpointError(
            f"concepts {[c.prompt for c in concepts]} differ from the checkpoint's "
            f"{[c['prompt'] for c in state['concepts']]}"
        )
    if denoiser is None or isinstance(denoiser, (str, os.PathLike)):
        # a model given by name loads in the dtype the run used
        from meshup_nb.registry import DTYPES, load_denoiser, resolve_device

        name = state.get("denoiser") if denoiser is None else os.fspath(denoiser)
        if not name:
            raise CheckpointError(f"checkpoint {path} does not name its model; pass denoiser=")
        denoiser = load_denoiser(name, device=resolve_device(device), dtype=DTYPES.get(state.get("dtype"), torch.float32))
    changed = setup_differences(state, denoiser, source_lora)
    if changed:
        raise CheckpointError(
            f"checkpoint {path} was written by a run on another setup: {'; '.join(changed)}. Resume with the "
            f"run's own model, dtype and source LoRA (meshup-nb deform: the --model, --dtype and --source-lora it "
            f"started with), or start over")
    try:
        # a painted plain run's weights are its maps' means; a painted field keeps its own default w
        weights = state["weights"] if maps is None or is_field else None
        deformer = deformer_cls(mesh, concepts, weights, weight_maps=maps,
                                denoiser=denoiser, config=config, checkpoint=path, device=device,
                                source_lora=source_lora)
    except ValueError as exc:  # ModelMismatchError: learned concepts of another base model
        raise CheckpointError(f"checkpoint {path} cannot be resumed with this model: {exc}") from exc
    load_state(deformer, state)
    return deformer


def differences(deformer, *, concepts: Sequence[Concept] | None = None, weights: Sequence[float] | None = None,
                config: DeformConfig | None = None, control: dict | None = None) -> list[str]:
    """What a new command asks for that the resumed ``deformer`` does not do, one line each
    ("concepts: ['a cone'] (checkpoint: ['a cube'])", "iterations: 20 (checkpoint: 6)")."""
    out = []
    if concepts is not None:
        mine = [c.prompt for c in deformer.concepts]
        asked = [c if isinstance(c, str) else c.prompt for c in concepts]
        if asked != mine:
            out.append(f"concepts: {asked} (checkpoint: {mine})")
    if weights is not None and not np.allclose(np.asarray(weights, float), deformer.weights, rtol=0, atol=1e-9):
        out.append(f"weights: {list(weights)} (checkpoint: {list(deformer.weights)})")
    if control is not None:
        for i, c in enumerate(deformer.concepts):
            asked = control.get(i)
            asked = None if asked is None else np.unique(np.asarray(asked, dtype=np.int64))
            mine = c.control
            if (asked is None) != (mine is None) or (asked is not None and not np.array_equal(asked, mine)):
                out.append(f"control of concept {i}: {'none' if asked is None else f'{len(asked)} vertices'} "
                           f"(checkpoint: {'none' if mine is None else f'{len(mine)} vertices'})")
    if config is not None:
        from meshup_nb.deform_config import resolve_config

        asked, mine = flat_dict(to_dict(resolve_config(config, deformer.denoiser))), flat_dict(deformer.config.to_dict())
        for key in sorted(set(asked) | set(mine)):
            if asked.get(key) != mine.get(key):
                out.append(f"{key}: {asked.get(key)!r} (checkpoint: {mine.get(key)!r})")
    return out
