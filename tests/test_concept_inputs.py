"""Concept inputs from the command line and the Python API: names that are paths, duplicate names,
prompts the bundled model cannot read, and image files of every mode, size and state (issue 35's
reproductions, each refused with one line naming the flag, or read correctly)."""
import io
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from tiny_random import random_tiny_denoiser

from meshup_nb.cli import CLIError, _cached_artifact, main
from meshup_nb.concepts import Concept, as_concepts, check_prompt, concept_records, image_concept
from meshup_nb.deform import Deformer
from meshup_nb.inversion import LearnedEmbedding, claim_token, install_embedding, prepare_images
from meshup_nb.mesh import icosphere
from meshup_nb.names import check_name, inside
from meshup_nb.tokens import model_fingerprint

TINY = ["--learn-steps", "1", "--iters", "1", "--set", "views=1", "--set", "raster_res=32", "--no-progress"]


def _square(side: int = 40) -> np.ndarray:
    """(side, side) uint8: a dark square on white."""
    img = np.full((side, side), 255, np.uint8)
    img[side // 4: 3 * side // 4, side // 4: 3 * side // 4] = 70
    return img


def _image_folder(folder):
    folder.mkdir(parents=True)
    Image.fromarray(_square()).convert("RGB").save(folder / "0.png")
    return folder


def _one_error_line(capsys) -> str:
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    return lines[0]


# ---- names are plain words, never paths (issue 35, item 1) -------------------------------------
@pytest.mark.parametrize("flag", ["--image-concept", "--mesh-concept"])
@pytest.mark.parametrize("name", ["../../../userproj/settings", "ABSOLUTE", "a/b", "..", "mug.v2", "my mug", ""])
def test_a_concept_name_that_is_a_path_is_refused_before_anything_is_written(tmp_path, monkeypatch, capsys, flag,
                                                                                  name):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "userproj").mkdir()
    (tmp_path / "userproj" / "settings.json").write_text('{"mine": true}\n')
    _image_folder(tmp_path / "img" / "ok")
    icosphere(1).save(tmp_path / "blob.obj")
    name = str(tmp_path / "abs") if name == "ABSOLUTE" else name
    value = "img/ok" if flag == "--image-concept" else "blob.obj"
    before = sorted(p for p in tmp_path.rglob("*"))
    code = main(["deform", "icosphere:1", flag, f"{name}={value}", *TINY, "--out", "o/x"])
    assert code == 2
    line = _one_error_line(capsys)
    assert flag in line and ("not a plain name" in line or "takes NAME=PATH" in line), line
    assert sorted(p for p in tmp_path.rglob("*")) == before  # not even --out was made
    assert (tmp_path / "userproj" / "settings.json").read_text() == '{"mine": true}\n'


@pytest.mark.parametrize("name", ["mug", "Mug_2", "a-b", "x" * 64])
def test_plain_names_pass_and_others_name_the_rule(name):
    assert check_name(name) == name
    for bad in ("x" * 65, "mug/../x", "/etc/x", "mügg", "a b", "", None, 3):
        with pytest.raises(ValueError, match="plain name: use 1 to 64 letters, digits, '-' and '_'"):
            check_name(bad, "image concept name")


def test_every_path_written_stays_inside_the_folder(tmp_path):
    out = tmp_path / "out"
    (out / "concepts").mkdir(parents=True)
    assert inside(out, "concepts", "mug-0123.safetensors") == out / "concepts" / "mug-0123.safetensors"
    for parts in (("..", "x"), ("concepts", "..", "..", "x"), (str(tmp_path / "elsewhere"),), (".",)):
        with pytest.raises(ValueError, match="outside the folder"):
            inside(out, *parts)
    # a symlinked cache folder leads out of --out: the CLI writes nothing through it
    (tmp_path / "elsewhere").mkdir()
    (out / "concepts").rmdir()
    (out / "concepts").symlink_to(tmp_path / "elsewhere")
    learned = []
    with pytest.raises(CLIError, match="outside the folder"):
        _cached_artifact(out, "mug", "ab" * 32, lambda: learned.append(1), lambda path: path)
    assert learned == [] and list((tmp_path / "elsewhere").iterdir()) == []


def test_python_api_refuses_path_names_before_learning():
    den = random_tiny_denoiser()
    with pytest.raises(ValueError, match="image concept name '../x' is not a plain name"):
        image_concept(den, torch.ones(1, 3, 32, 32), name="../x", progress=False)
    assert claim_token(den) == "<concept0>"  # no token was claimed, nothing learned
    with pytest.raises(ValueError, match="mesh concept name '/tmp/y' is not a plain name"):
        Concept("a <concept0>", kind="mesh", name="/tmp/y")
    assert Concept("a tall cube").name == "tall cube"  # a text concept's name is a label only


# ---- duplicate names, and artifacts keyed by content (issue 34, 4.12) --------------------------
def _embedding(den, seed: int, name: str = "mug") -> LearnedEmbedding:
    vector = torch.randn(den.text_encoder.embedding.embedding_dim, generator=torch.Generator().manual_seed(seed))
    return LearnedEmbedding(token="<concept0>", vector=vector, model=den.name, fingerprint=model_fingerprint(den),
                            name=name)


def _learned(den, seed: int, name: str = "mug") -> Concept:
    emb = _embedding(den, seed, name)
    return Concept(emb.prompt, kind="image", name=name, extras={"embedding": emb})


def test_two_learned_concepts_with_one_name_are_refused_up_front():
    den = random_tiny_denoiser()
    a, b = _learned(den, 0), _learned(den, 1)
    with pytest.raises(ValueError, match=r"learned concepts \['mug'\] are given more than once"):
        as_concepts([a, "a cube", b])
    with pytest.raises(ValueError, match="more than once"):
        Deformer(icosphere(1), [a, b], denoiser=den)
    assert len(as_concepts([a, "a cube", "a cube"])) == 3  # text prompts may repeat


def test_same_named_artifacts_get_their_own_files_and_records_do_not_churn(tmp_path):
    den = random_tiny_denoiser()
    a, b = _learned(den, 0), _learned(den, 1)
    first, second = a.save_artifact(tmp_path).to_dict(tmp_path), b.save_artifact(tmp_path).to_dict(tmp_path)
    assert first["artifact"]["path"] != second["artifact"]["path"]
    files = {p.name: p.stat().st_mtime_ns for p in tmp_path.iterdir()}
    assert len(files) == 2 and all(f.startswith("concept_image_") for f in files)
    # saving and recording again rewrites nothing: same dicts, same files untouched
    assert (a.save_artifact(tmp_path).to_dict(tmp_path), b.save_artifact(tmp_path).to_dict(tmp_path)) == (first, second)
    assert {p.name: p.stat().st_mtime_ns for p in tmp_path.iterdir()} == files
    for record, concept in ((first, a), (second, b)):
        loaded = Concept.from_dict(record, folder=tmp_path)
        assert torch.equal(loaded.artifact.vector, concept.artifact.vector)
    # the same artifact saved by another concept object goes to the same file
    assert concept_records([_learned(den, 0)], tmp_path)[0]["artifact"]["path"] == first["artifact"]["path"]


def test_recording_a_concept_writes_nothing_and_leaves_it_as_it_was(tmp_path):
    den = random_tiny_denoiser()
    concept = _learned(den, 0)
    with pytest.raises(ValueError, match=r"has no file yet .*concept.save_artifact\(folder\)"):
        concept.to_dict(tmp_path)
    assert list(tmp_path.iterdir()) == [] and set(concept.extras) == {"embedding"}
    saved = concept.save_artifact(tmp_path)
    assert saved is not concept and set(concept.extras) == {"embedding"}  # the original is not changed
    assert Path(saved.extras["path"]).parent == tmp_path and saved.to_dict(tmp_path)["artifact"]["path"] == \
        Path(saved.extras["path"]).name
    assert saved.save_artifact(tmp_path) is saved  # its file holds what it records: nothing to do
    Path(saved.extras["path"]).write_bytes(b"changed")
    with pytest.raises(ValueError, match="its file changed"):
        saved.to_dict(tmp_path)
    assert concept_records([saved], tmp_path) == concept_records([concept], tmp_path)  # written again, same name
    assert Concept.from_dict(concept_records([saved], tmp_path)[0], folder=tmp_path).artifact.token == "<concept0>"


def test_duplicate_names_on_the_command_line_are_refused_before_learning(tmp_path, capsys):
    images = _image_folder(tmp_path / "img")
    code = main(["deform", "icosphere:1", "--image-concept", f"a={images}", "--mesh-concept", f"a={images}",
                 *TINY, "--out", str(tmp_path / "o")])
    assert code == 2
    line = _one_error_line(capsys)
    assert "--mesh-concept" in line and "a concept named 'a' is already given (--image-concept" in line
    assert "learning" not in capsys.readouterr().out and not (tmp_path / "o").exists()


# ---- prompts (issue 35, items 6 and 7, and the unclear messages) -------------------------------
@pytest.mark.parametrize("prompt", ["🐰🎲", "!!!", "a", ", a 3d rendering"])
def test_a_prompt_without_a_vocabulary_word_is_refused_on_the_bundled_model(prompt):
    den = random_tiny_denoiser()
    with pytest.raises(ValueError, match="holds no word the bundled model knows besides filler"):
        check_prompt(den, prompt)
    with pytest.raises(ValueError, match="would run as the empty prompt"):
        Deformer(icosphere(1), [prompt], denoiser=den)
    check_prompt(den, "a cube")  # a real prompt passes


def test_a_reserved_token_that_no_concept_learned_is_refused():
    den = random_tiny_denoiser()
    with pytest.raises(ValueError, match=r"uses the token\(s\) \['<concept0>'\], which no concept learned"):
        check_prompt(den, "a <concept0>")
    install_embedding(den, _embedding(den, 0))
    check_prompt(den, "a <concept0>")  # once learned (installed) it is a word like any other
    with pytest.raises(ValueError, match=r"\['<concept3>'\]"):
        check_prompt(den, "a <concept0> on a <concept3>")


@pytest.mark.parametrize("prompt, message", [
    ("", "--concept '' is an empty prompt"),
    ("   ", "--concept '   ' is an empty prompt"),
    ("🐰🎲", "--concept '🐰🎲': prompt '🐰🎲' holds no word the bundled model knows"),
    ("!!!", "would run as the empty prompt"),
    ("a <concept0>", "--concept 'a <concept0>': prompt 'a <concept0>' uses the token(s) ['<concept0>']"),
])
@pytest.mark.parametrize("command", ["deform", "keyframes"])
def test_bad_prompts_on_the_command_line_are_one_line(tmp_path, capsys, command, prompt, message):
    extra = ["--concept", "a cube"] if command == "keyframes" else []
    code = main([command, "icosphere:1", "--concept", prompt, *extra, "--iters", "1", "--no-progress",
                 "--out", str(tmp_path / "o")])
    assert code == 2
    assert message in _one_error_line(capsys)
    assert not (tmp_path / "o").exists()


def test_a_long_prompt_is_echoed_cut_short(tmp_path, capsys):
    prompt = "a cube " * 1500
    assert main(["deform", "icosphere:1", "--concept", prompt, "--out", str(tmp_path / "o")]) == 2
    line = _one_error_line(capsys)
    assert "(10500 characters)" in line and "reads at most" in line and len(line) < 600
    unknown = "zorblax " * 1500
    assert main(["deform", "icosphere:1", "--concept", unknown, "--out", str(tmp_path / "o")]) == 2
    line = _one_error_line(capsys)
    assert "and 1490 more" in line and len(line) < 1500


# ---- image files (issue 35, items 8 and 9, and unreadable inputs) ------------------------------
def _reference() -> torch.Tensor:
    return prepare_images(np.repeat(_square()[..., None], 3, axis=-1), 32)


@pytest.mark.parametrize("mode", ["I;16", "I", "F", "L", "LA", "P", "RGBA", "1"])
def test_image_modes_read_as_the_picture_they_hold(tmp_path, mode):
    grey = _square()
    if mode == "I;16":  # the reproduction: a 16-bit greyscale PNG, once read as 99.6% white
        image = Image.fromarray(grey.astype(np.uint16) * 257)
        image.save(tmp_path / "a.png")
        assert Image.open(tmp_path / "a.png").mode == "I;16"
        image = str(tmp_path / "a.png")
    elif mode == "I":
        image = Image.fromarray(grey.astype(np.int32) * 257)
    elif mode == "F":
        image = Image.fromarray(grey.astype(np.float32) / 255)
    elif mode == "1":
        image = Image.fromarray(grey > 128).convert("1")
    else:
        image = Image.fromarray(grey).convert(mode)
    assert isinstance(image, str) or image.mode == mode
    got = prepare_images(image, 32)
    expected = _reference() if mode != "1" else prepare_images(np.where(grey > 128, 255, 0).astype(np.uint8), 32)
    torch.testing.assert_close(got, expected, atol=1 / 255 + 1e-6, rtol=0)  # 16-bit to 8-bit rounding at most
    white = float((got > 0.99).float().mean())
    assert 0.4 < white < 0.8  # the square's border of white, not a white page


def test_grey_values_beyond_their_range_are_refused():
    with pytest.raises(ValueError, match=r"F image values lie in \[300, 300\]"):
        prepare_images(Image.fromarray(np.full((16, 16), 300.0, np.float32)), 32)
    with pytest.raises(ValueError, match=r"I image values lie in \[-5, -5\]"):
        prepare_images(Image.fromarray(np.full((16, 16), -5, np.int32)), 32)


def test_a_fully_transparent_image_warns_naming_the_file(tmp_path):
    Image.fromarray(np.zeros((24, 24, 4), np.uint8)).save(tmp_path / "ghost.png")
    with pytest.warns(UserWarning, match=r"ghost\.png\) is fully transparent"):
        prepare_images([str(tmp_path / "ghost.png")], 32)
    partly = np.zeros((24, 24, 4), np.uint8)
    partly[8:16, 8:16] = 255
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        prepare_images(partly, 32)  # some opaque pixels: no warning


def _png_claiming(path, width: int, height: int) -> None:
    """A small PNG whose header claims ``width`` x ``height`` (Pillow refuses it on opening, as it
    would a real one of that size: the check reads only the header)."""
    buf = io.BytesIO()
    Image.fromarray(np.zeros((8, 8), np.uint8)).save(buf, "PNG")
    data = bytearray(buf.getvalue())
    data[16:24] = struct.pack(">II", width, height)  # IHDR's width and height
    data[29:33] = struct.pack(">I", zlib.crc32(bytes(data[12:29])))
    path.write_bytes(bytes(data))


def test_a_huge_image_is_a_clear_error(tmp_path, capsys):
    _png_claiming(tmp_path / "huge.png", 14000, 14000)
    with pytest.raises(ValueError, match=r"huge\.png\): too large to open safely \(Image size \(196000000 pixels\)"):
        prepare_images(str(tmp_path / "huge.png"), 32)
    code = main(["deform", "icosphere:1", "--image-concept", f"big={tmp_path / 'huge.png'}", *TINY,
                 "--out", str(tmp_path / "o")])
    assert code == 2
    line = _one_error_line(capsys)
    assert "--image-concept" in line and "huge.png" in line and "downscale the file first" in line


def test_an_unreadable_image_names_the_flag_and_file_before_anything_is_learned(tmp_path, capsys):
    good = _image_folder(tmp_path / "good")
    bad = _image_folder(tmp_path / "bad")
    (bad / "a.png").write_text("not an image\n")
    code = main(["deform", "icosphere:1", "--image-concept", f"good={good}", "--image-concept", f"bad={bad}",
                 *TINY, "--out", str(tmp_path / "o")])
    assert code == 2
    line = _one_error_line(capsys)
    assert f"--image-concept 'bad={bad}'" in line and "a.png" in line and "cannot read it as an image" in line
    assert "output folder is writable" not in line
    assert "learning" not in capsys.readouterr().out  # the good one was not learned first
    assert not list(tmp_path.glob("o/concepts/*"))


def test_a_mesh_concept_takes_a_built_in_mesh_and_bad_meshes_name_the_flag(tmp_path, capsys):
    (tmp_path / "empty.obj").write_text("# nothing\n")
    for spec, message in ((f"bad={tmp_path / 'nosuch.obj'}", "nosuch.obj"), ("bad=icosphere:99", "icosphere:99"),
                          (f"bad={tmp_path / 'empty.obj'}", "empty.obj")):
        # icosphere:1 first: it is accepted, and not learned before the second concept fails
        code = main(["deform", "icosphere:1", "--mesh-concept", "ball=icosphere:1", "--mesh-concept", spec, *TINY,
                     "--out", str(tmp_path / "o")])
        assert code == 2
        line = _one_error_line(capsys)
        assert f"--mesh-concept {spec!r}" in line and message in line, line
        assert "learning" not in capsys.readouterr().out
