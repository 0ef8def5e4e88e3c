"""Textual inversion on tiny seeded components: the bundled architecture (reserved tokens) and the
T5 / CLIP adapters (added tokens), image preparation, and embedding files."""
import numpy as np
import pytest
import torch
from guidance.guidance_components import if_denoiser, sd_denoiser
from sd_pipeline import sd_pipeline
from tiny_random import random_tiny_denoiser

from meshup_nb.concepts import image_concept, load_concept, prepare_concepts
from meshup_nb.deform import DeformConfig, Deformer
from meshup_nb.guidance import BlendedScoreDistillation
from meshup_nb.inversion import (
    InversionConfig,
    LearnedEmbedding,
    ModelMismatchError,
    TextualInversion,
    claim_token,
    invert_images,
    load_embedding,
    model_fingerprint,
    prepare_images,
)
from meshup_nb.mesh import icosphere

PROMPTS = ["a cube", "", "a tall cone", "a sphere, a 3d rendering"]
# the same embedding row in another copy of the text encoder: float32 to the last bits that copy's
# kernels may choose (they differ by CPU, ~1e-6 on a model this small)
OTHER_COPY = dict(rtol=1e-5, atol=1e-5)


_tiny = random_tiny_denoiser


def _images(n: int = 2, side: int = 40) -> torch.Tensor:
    """Dark squares of different sizes on white: (n,3,side,side)."""
    x = torch.ones(n, 3, side, side)
    for i in range(n):
        r = side // 4 + 2 * i
        x[i, :, side // 2 - r : side // 2 + r, side // 2 - r : side // 2 + r] = 0.3
    return x


def _config(**kw) -> InversionConfig:
    return InversionConfig(**{"steps": 3, "lr": 0.05, "batch_size": 4, **kw})


def test_inversion_steps_lower_the_loss():
    den = _tiny()
    inv = TextualInversion(den, _images(), config=_config(seed=1))
    batch = inv.sample_batch()  # a fixed held-out batch
    with torch.no_grad():
        start = float(inv.loss(*batch))
    after = []
    for _ in range(4):
        for _ in range(5):
            inv.step()
        with torch.no_grad():
            after.append(float(inv.loss(*batch)))
    assert np.mean(after) < start
    assert len(inv.losses) == 20


def test_learned_token_changes_the_encoder_only_through_its_slot():
    den = _tiny()
    table = den.text_encoder.embedding.weight.clone()
    before = den.encode(PROMPTS).clone()
    emb = invert_images(den, _images(), config=_config(), progress=False)
    assert emb.token == "<concept0>" and emb.prompt == "a <concept0>"
    row = den.text_encoder.tokenizer.index[emb.token]
    after_table = den.text_encoder.embedding.weight
    others = torch.arange(len(table)) != row
    assert torch.equal(after_table[others], table[others])
    assert torch.equal(after_table[row], emb.vector)
    assert not torch.equal(table[row], emb.vector)
    assert torch.equal(den.encode(PROMPTS), before)
    # the cache saw the row change: a prompt with the token is recomputed
    with torch.no_grad():
        fresh = den.text_encoder([den.prompt_text(emb.prompt)])
    assert torch.equal(den.encode([emb.prompt]), fresh.to(den.dtype))


def test_token_works_like_a_word_in_a_blend():
    den = _tiny()
    concept = image_concept(den, _images(), name="square", config=_config(), progress=False)
    assert concept.kind == "image" and concept.prompt == "a <concept0>" and concept.name == "square"
    bsd = BlendedScoreDistillation(den)
    images = torch.rand(2, 3, 32, 32, generator=torch.Generator().manual_seed(0), requires_grad=True)
    out = bsd(images, ["a cube", concept.prompt], [0.5, 0.5], generator=torch.Generator().manual_seed(1))
    out.loss.backward()
    assert torch.isfinite(images.grad).all() and images.grad.abs().sum() > 0
    # the Deformer re-installs it idempotently (same token, same row) and blends it like a word
    assert prepare_concepts(den, [concept])[0] == concept
    d = Deformer(icosphere(1), ["a cube", concept], [0.5, 0.5], denoiser=den,
                 config=DeformConfig(iterations=1, views=2, raster_res=32))
    assert d.concepts[1].prompt == "a <concept0>" and np.isfinite(d.step()["loss"])


def test_concepts_claim_distinct_reserved_tokens():
    den = _tiny()
    first = invert_images(den, _images(), config=_config(steps=1), progress=False)
    second = invert_images(den, _images(), config=_config(steps=1), progress=False)
    assert (first.token, second.token) == ("<concept0>", "<concept1>")
    with pytest.raises(ValueError, match="already claimed"):
        claim_token(den, token="<concept0>")
    with pytest.raises(ValueError, match="reserved tokens"):
        claim_token(den, token="<mycat>")


def test_embedding_file_round_trip(tmp_path):
    den = _tiny()
    emb = invert_images(den, _images(), name="square", config=_config(), progress=False)
    path = emb.save(tmp_path / "square.safetensors")
    assert path.stat().st_size < 4096  # one 64-float row plus metadata
    loaded = LearnedEmbedding.load(path)
    assert torch.equal(loaded.vector, emb.vector)
    assert (loaded.token, loaded.model, loaded.fingerprint, loaded.name) == (emb.token, "tiny", emb.fingerprint, "square")

    fresh = _tiny()  # same base model, loaded again
    installed = load_embedding(fresh, path)
    assert installed.token == emb.token
    torch.testing.assert_close(fresh.encode([emb.prompt]), den.encode([emb.prompt]), **OTHER_COPY)
    concept = load_concept(_tiny(), path)
    assert concept.kind == "image" and concept.prompt == emb.prompt


def test_embedding_moves_to_a_free_slot_when_its_own_is_taken(tmp_path):
    den = _tiny()
    emb = invert_images(den, _images(), config=_config(steps=1), progress=False)
    path = emb.save(tmp_path / "e.safetensors")
    other = _tiny()
    claim_token(other, "someone else")  # takes <concept0>
    installed = load_embedding(other, path)
    assert installed.token == "<concept1>"
    torch.testing.assert_close(other.encode([installed.prompt]), den.encode([emb.prompt]), **OTHER_COPY)


def test_mismatched_embedding_files_are_refused(tmp_path):
    den = _tiny(seed=0)
    path = invert_images(den, _images(), config=_config(steps=1), progress=False).save(tmp_path / "e.safetensors")
    with pytest.raises(ModelMismatchError, match="learned on model 'tiny'.*fingerprint"):
        load_embedding(_tiny(seed=7), path)
    with pytest.raises(ModelMismatchError):
        load_embedding(sd_denoiser(), path)
    truncated = tmp_path / "cut.safetensors"
    truncated.write_bytes(path.read_bytes()[:40])
    with pytest.raises(ValueError, match="not a readable safetensors"):
        LearnedEmbedding.load(truncated)
    from safetensors.torch import save_file

    foreign = tmp_path / "foreign.safetensors"
    save_file({"x": torch.zeros(3)}, str(foreign))
    with pytest.raises(ValueError, match="not a meshup_nb textual-inversion embedding"):
        LearnedEmbedding.load(foreign)
    with pytest.raises(FileNotFoundError):
        LearnedEmbedding.load(tmp_path / "missing.safetensors")


def test_embedding_file_is_what_diffusers_load_textual_inversion_reads(tmp_path):
    from safetensors import safe_open

    den = sd_denoiser()
    emb = invert_images(den, _images(side=16), config=_config(steps=2), progress=False)
    path = emb.save(tmp_path / "learned_embeds.safetensors")
    with safe_open(str(path), framework="pt") as f:
        assert list(f.keys()) == [emb.token]  # diffusers' single-tensor layout {token: (D,)}
    fresh = sd_denoiser()
    pipe = sd_pipeline(fresh)
    pipe.load_textual_inversion(str(path))
    row = pipe.tokenizer.convert_tokens_to_ids(emb.token)
    assert row != pipe.tokenizer.unk_token_id
    assert torch.equal(pipe.text_encoder.get_input_embeddings().weight[row], emb.vector)
    # the token means the same there
    torch.testing.assert_close(fresh.encode([emb.prompt]), den.encode([emb.prompt]), **OTHER_COPY)


def test_version_1_embedding_files_still_load(tmp_path):
    import json

    from safetensors.torch import save_file

    vector = torch.randn(64, generator=torch.Generator().manual_seed(0))
    den = _tiny()
    old = tmp_path / "old.safetensors"
    save_file({"embedding": vector}, str(old), metadata=dict(
        format="meshup_nb.embedding", version="1", token="<concept2>", model=json.dumps("tiny"),
        fingerprint=model_fingerprint(den), name="old", template="a {}"))
    installed = load_embedding(den, old)
    assert installed.token == "<concept2>" and torch.equal(installed.vector, vector)
    assert torch.equal(den.text_encoder.embedding.weight[den.text_encoder.tokenizer.index["<concept2>"]], vector)


# ---- images ------------------------------------------------------------------------------------
def test_prepare_images_composites_rgba_on_white_and_resizes():
    rgba = np.zeros((20, 30, 4), dtype=np.uint8)  # fully transparent black, not square
    rgba[5:15, 10:20] = [0, 0, 0, 255]  # an opaque black square
    out = prepare_images([rgba, torch.rand(3, 64, 64)], 32)
    assert out.shape == (2, 3, 32, 32) and out.dtype == torch.float32
    assert out.min() >= 0 and out.max() <= 1
    assert torch.equal(out[0, :, 0, 0], torch.ones(3))  # transparent (and padded) corners are white
    assert out[0, :, 16, 16].max() < 0.05  # the opaque square stays black
    grey = prepare_images(np.full((16, 16), 0.25, dtype=np.float32), 16)
    assert torch.allclose(grey, torch.full((1, 3, 16, 16), 0.25))


def test_prepare_images_reads_files(tmp_path):
    from PIL import Image

    path = tmp_path / "a.png"
    Image.fromarray(np.full((24, 24, 4), [255, 0, 0, 0], dtype=np.uint8)).save(path)
    with pytest.warns(UserWarning, match=r"a\.png\) is fully transparent"):
        assert torch.equal(prepare_images(str(path), 24), torch.ones(1, 3, 24, 24))  # alpha 0 -> background


@pytest.mark.parametrize(
    "image, error, message",
    [
        (np.zeros((0, 0, 3), dtype=np.uint8), ValueError, "empty"),
        (torch.zeros(3, 0, 5), ValueError, "empty"),
        (np.zeros((16, 16, 3), dtype=np.int32), TypeError, "dtype int32"),
        (torch.zeros(3, 16, 16, dtype=torch.bool), TypeError, "dtype torch.bool"),
        (np.zeros((1, 1, 3), dtype=np.uint8), ValueError, "1x1 pixels"),
        (np.full((16, 16, 3), 255.0), ValueError, r"\[0, 1\]"),
        (np.full((16, 16, 3), np.nan, dtype=np.float32), ValueError, "NaN"),
        (np.zeros((16, 16, 2), dtype=np.uint8), ValueError, "shape"),
        ("no/such/image.png", FileNotFoundError, "no image file"),
        (42, TypeError, "int"),
        ([], ValueError, "no images"),
    ],
)
def test_bad_images_get_clear_errors(image, error, message):
    with pytest.raises(error, match=message):
        prepare_images(image, 32)


def test_bad_images_fail_before_a_token_is_claimed():
    den = _tiny()
    with pytest.raises(ValueError, match="1x1"):
        invert_images(den, np.zeros((1, 1, 3), dtype=np.uint8), config=_config(), progress=False)
    assert claim_token(den) == "<concept0>"


# ---- T5 (DeepFloyd IF) and CLIP (Stable Diffusion) encoders ------------------------------------
@pytest.mark.parametrize("make", [if_denoiser, sd_denoiser], ids=["t5", "clip"])
def test_hf_encoders_learn_an_added_token(make):
    den = make()
    prompts = ["a dog", "", "a red cat"]
    before = den.encode(prompts).clone()
    table = den.text_encoder.embedding.weight.clone()
    emb = invert_images(den, _images(side=16), config=_config(steps=2, init="dog"), progress=False)
    assert emb.token == "<concept0>"
    tok = den.text_encoder.tokenizer
    row = tok.convert_tokens_to_ids(emb.token)
    assert tok.tokenize(f"a {emb.token}, a 3d rendering")[1] == emb.token
    weight = den.text_encoder.embedding.weight
    assert weight.shape[0] == max(len(table), row + 1)
    assert torch.equal(weight[: len(table)], table)  # no old row moved
    assert torch.equal(weight[row], emb.vector)
    assert torch.equal(den.encode(prompts), before)
    assert not torch.equal(den.encode([emb.prompt]), den.encode(["a dog"]))
    with pytest.raises(ValueError, match="own vocabulary"):
        claim_token(den, token="dog")


def test_hf_embedding_round_trip(tmp_path):
    den = sd_denoiser()
    emb = invert_images(den, _images(side=16), config=_config(steps=2), progress=False)
    path = emb.save(tmp_path / "clip.safetensors")
    fresh = sd_denoiser()
    installed = load_embedding(fresh, path)
    torch.testing.assert_close(fresh.encode([installed.prompt]), den.encode([emb.prompt]), **OTHER_COPY)
