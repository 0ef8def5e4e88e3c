import random
import re

import pytest
import torch

from meshup_nb.models.tiny import TinyModelConfig, build_text_encoder
from meshup_nb.models.tiny.text import PAD, SUFFIX


@pytest.fixture(scope="module")
def encoder():
    torch.manual_seed(0)
    return build_text_encoder(TinyModelConfig())


def test_tokenizer_round_trips_captions(encoder):
    tok = encoder.tokenizer
    for caption in ["a cube", "a tall twisted star", "a flat cone" + SUFFIX, "a <concept3>"]:
        assert tok.decode(tok.encode(caption)) == caption


def test_null_prompt_is_all_padding(encoder):
    assert encoder.tokenizer("")[0].tolist() == [0] * encoder.tokenizer.max_length


def test_unknown_word_lists_vocabulary(encoder):
    with pytest.raises(ValueError) as info:
        encoder.tokenizer("a giraffe")
    message = str(info.value)
    assert "giraffe" in message and "cube" in message and "octahedron" in message


def test_too_long_caption_is_rejected(encoder):
    with pytest.raises(ValueError, match="at most"):
        encoder.tokenizer(" ".join(["a"] * 20))


def test_encoder_output_shape_and_prompt_dependence(encoder):
    out = encoder(["a cube", "a sphere", ""])
    assert out.shape == (3, encoder.tokenizer.max_length, 64)
    assert not torch.allclose(out[0], out[1])


def test_reserved_tokens_exist_for_new_concepts(encoder):
    assert len(encoder.tokenizer.reserved_tokens) == 16


# ---- the tokenizers/transformers implementation gives the ids of the original word tokenizer ----
def _reference_ids(vocabulary: list[str], text: str, max_length: int = 12) -> list[int] | None:
    """The bundled model's tokenizer as its weights were trained with, re-stated: lower-case, keep
    the regex matches (<token> | [a-z0-9]+ | ","), look each up, pad with 0; None for an unknown
    word or a too long caption."""
    words = re.findall(r"<[a-z0-9_\-]+>|[a-z0-9]+|,", text.lower())
    index = {w: i for i, w in enumerate(vocabulary)}
    if any(w not in index for w in words) or len(words) > max_length:
        return None
    return [index[w] for w in words] + [0] * (max_length - len(words))


def _captions(n: int, vocabulary: list[str]) -> list[str]:
    rng = random.Random(0)
    pieces = [w for w in vocabulary if w != PAD] + ["giraffe", "<concept99>", "3D", "Cube", "CONE", "x"]
    glue = [" ", "  ", ",", ", ", ".", "-", "!", "\t", "'s ", "é", "<", ">", ""]
    return ["".join(rng.choice(pieces) + rng.choice(glue) for _ in range(rng.randint(0, 9))) for _ in range(n)]


def test_ids_equal_the_original_word_tokenizer(encoder):
    tok = encoder.tokenizer
    captions = _captions(400, tok.vocabulary) + ["", "<pad>", "<PAD> a cube", "a,,b", " a  cube ", "a<concept3>x"]
    known = 0
    for caption in captions:
        expected = _reference_ids(tok.vocabulary, caption)
        if expected is None:
            with pytest.raises(ValueError):
                tok.encode(caption)
            continue
        known += 1
        assert tok.encode(caption) == expected, caption
        assert tok([caption])[0].tolist() == expected
        words = [tok.vocabulary[i] for i in expected if i != 0]
        assert tok.decode(expected) == " ".join(words).replace(" ,", ",")
    assert known > 100  # the comparison covered many valid captions, not only errors


SHIPPED_PROMPTS = ["a cube", "", "a tall twisted cube, a 3d rendering", "a <concept3>", "A Flat  Cone,a 3D rendering.",
                   "a sphere, a 3d rendering"]
# recorded from the shipped weights with the original word tokenizer
SHIPPED_IDS = [[1, 7], [], [1, 14, 16, 7, 5, 1, 3, 4], [1, 20], [1, 15, 9, 5, 1, 3, 4], [1, 6, 5, 1, 3, 4]]
SHIPPED_OUT = [-0.091716, -0.117858, -0.130349, -0.069655, -0.010794, -0.03959]  # out[:, 0, 0]
SHIPPED_SUM = [0.600573, 0.615721, 0.725301, 0.501092, 0.156407, 0.108102]  # out.sum((1, 2))


def test_shipped_text_encoder_reads_the_same_ids_and_gives_the_same_output():
    from meshup_nb.models.tiny import load_components

    enc = load_components()["text_encoder"]
    ids = enc.tokenizer(SHIPPED_PROMPTS)
    assert ids.tolist() == [row + [0] * (12 - len(row)) for row in SHIPPED_IDS]
    reference = torch.tensor([_reference_ids(enc.tokenizer.vocabulary, p) for p in SHIPPED_PROMPTS])
    with torch.no_grad():
        out = enc(SHIPPED_PROMPTS)
        assert torch.equal(out, enc.embed_ids(reference))
    assert torch.allclose(out[:, 0, 0], torch.tensor(SHIPPED_OUT), atol=2e-6)
    assert torch.allclose(out.sum((1, 2)), torch.tensor(SHIPPED_SUM), atol=2e-5)


def test_the_tokenizer_is_a_transformers_fast_tokenizer(encoder, tmp_path):
    from transformers import AutoTokenizer, PreTrainedTokenizerFast

    hf = encoder.tokenizer.hf_tokenizer
    assert isinstance(hf, PreTrainedTokenizerFast) and hf.pad_token_id == 0
    hf.save_pretrained(tmp_path)
    again = AutoTokenizer.from_pretrained(tmp_path)
    caption = "a tall cube, a 3d rendering"
    assert again(caption, padding="max_length").input_ids == encoder.tokenizer.encode(caption)
    assert encoder.tokenizer.convert_tokens_to_ids("<concept2>") == hf.convert_tokens_to_ids("<concept2>") == 19
