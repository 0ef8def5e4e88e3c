"""Keyframe sets under faults and with learned concepts: Ctrl-C records what finished and cancels
the rest, hand-edited manifests are refused naming the file, and an image concept's embedding
travels with the manifest by file and fingerprint (a keyframe reproduces the Deformer's result)."""
import json
import re
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
import torch

from meshup_nb.cli import main
from meshup_nb.concepts import Concept, ConceptArtifactError, image_concept
from meshup_nb.deform import DeformConfig, Deformer
from meshup_nb.inversion import InversionConfig
from meshup_nb.keyframes import KeyframeSet, read_manifest, simplex_grid
from meshup_nb.keyframes import workers as keyframe_workers
from meshup_nb.mesh import icosphere
from meshup_nb.registry import load_denoiser

CFG = DeformConfig(iterations=2, views=1, raster_res=32)


def test_ctrl_c_records_finished_keyframes_and_cancels_the_rest(tmp_path, monkeypatch):
    ks = KeyframeSet(icosphere(1), ["a cube", "a cone"], simplex_grid(2, 2), tmp_path / "kf", config=CFG)
    real = keyframe_workers.as_completed

    def interrupted_after_the_first(futures, *a, **k):
        first = next(iter(real(futures)))
        first.result()
        raise KeyboardInterrupt  # Ctrl-C while waiting for the others

    monkeypatch.setattr(keyframe_workers, "as_completed", interrupted_after_the_first)
    with ThreadPoolExecutor(1) as pool:
        with pytest.raises(KeyboardInterrupt):
            ks.run(pool, progress=False)
    statuses = [k["status"] for k in json.loads(ks.manifest_path.read_text())["keyframes"]]
    assert statuses.count("done") >= 1 and len(ks.pending()) == 3 - statuses.count("done")
    assert len(ks.pending()) >= 1  # the queued keyframes were cancelled, not run
    monkeypatch.undo()
    with ThreadPoolExecutor(1) as pool:
        ks.run(pool, progress=False)  # the rerun resumes with what is left
    assert ks.pending() == []


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    folder = tmp_path_factory.mktemp("kf") / "kf"
    ks = KeyframeSet(icosphere(1), ["a cube", "a cone"], simplex_grid(2, 1), folder, config=CFG)
    with ThreadPoolExecutor(1) as pool:
        ks.run(pool, progress=False)
    return folder, json.loads((folder / "manifest.json").read_text())


@pytest.mark.parametrize("edit, message", [
    (lambda m: "{not json", "is not valid JSON"),
    (lambda m: json.dumps({k: v for k, v in m.items() if k != "config"}), "missing 'config'"),
    (lambda m: json.dumps({**m, "keyframes": {"0": 1}}), "'keyframes' must be a list"),
    (lambda m: json.dumps({**m, "keyframes": [m["keyframes"][0], {**m["keyframes"][1], "file": "keyframe_000.npy"}]}),
     r"keyframes\[1\] is 'done' but names file 'keyframe_000.npy'"),
])
def test_malformed_manifests_are_refused_naming_the_file(finished, tmp_path, edit, message):
    folder, manifest = finished
    (tmp_path / "manifest.json").write_text(edit(manifest))
    with pytest.raises(ValueError, match=message) as info:
        read_manifest(tmp_path / "manifest.json")
    assert "manifest.json" in str(info.value)


def test_keyframes_with_an_unknown_word_fail_before_creating_the_folder(tmp_path, capsys):
    code = main(["keyframes", "icosphere:1", "--concept", "a cube", "--concept", "a zorblax", "--iters", "1",
                 "--out", str(tmp_path / "kf")])
    assert code == 2
    assert "zorblax" in capsys.readouterr().err
    assert not (tmp_path / "kf").exists()


def _images() -> torch.Tensor:
    x = torch.ones(2, 3, 40, 40)
    x[:, :, 10:30, 10:30] = 0.3
    return x


def test_a_keyframe_with_an_image_concept_reproduces_the_deformer(tmp_path):
    den = load_denoiser("tiny")
    concept = image_concept(den, _images(), name="square", config=InversionConfig(steps=2, lr=0.05, batch_size=2),
                            progress=False)
    weights = np.array([[0.5, 0.5]])
    ks = KeyframeSet(icosphere(1), [concept, Concept("a cube")], weights, tmp_path / "kf", config=CFG)
    manifest = ks.manifest()
    record = manifest["concepts"][0]["artifact"]
    assert re.fullmatch(r"concept_image_[0-9a-f]{16}\.safetensors", record["path"])  # named by content, never by name
    assert len(record["sha256"]) == 64 and record["fingerprint"]
    with ThreadPoolExecutor(1) as pool:
        ks.run(pool, progress=False)
    direct = Deformer(icosphere(1), [concept, "a cube"], [0.5, 0.5], denoiser=load_denoiser("tiny"), config=CFG)
    direct.run(progress=False)
    # two copies of the model, each loaded on its own: float32 vertices after two Adam steps, to the
    # last bits the copies' kernels may choose (CPU-dependent)
    np.testing.assert_allclose(ks.vertices()[0], direct.result_vertices().astype(np.float32), rtol=0, atol=1e-5)
    # without its embedding the concept would be an untrained word: a changed or missing file stops it
    reopened = KeyframeSet.open(tmp_path / "kf", source=icosphere(1))
    assert reopened.concepts[0].prompt == concept.prompt and "embedding" in reopened.concepts[0].extras
    (tmp_path / "kf" / record["path"]).write_bytes(b"changed")
    with pytest.raises(ConceptArtifactError, match="changed since it was recorded"):
        KeyframeSet.open(tmp_path / "kf", source=icosphere(1))
    (tmp_path / "kf" / record["path"]).unlink()
    with pytest.raises(ConceptArtifactError, match="is missing"):
        KeyframeSet.open(tmp_path / "kf", source=icosphere(1))


def test_an_artifact_of_another_model_is_refused(tmp_path):
    from tiny_random import random_tiny_denoiser

    den = load_denoiser("tiny")
    concept = image_concept(den, _images(), name="square", config=InversionConfig(steps=1, batch_size=2),
                            progress=False)
    data = concept.save_artifact(tmp_path).to_dict(tmp_path)
    with pytest.raises(ConceptArtifactError, match="learned on model"):
        Concept.from_dict(data, denoiser=random_tiny_denoiser(0), folder=tmp_path)
    assert Concept.from_dict(data, denoiser=load_denoiser("tiny"), folder=tmp_path).kind == "image"
