import pytest
import torch

from meshup_nb.models.tiny import TinyModelConfig, build_text_encoder
from meshup_nb.models.tiny.text import SUFFIX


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
