"""The training script's sampling helpers (the training loop itself is exercised by retraining)."""
import numpy as np
import pytest

from meshup_nb.models.tiny.shapes import all_specs
from meshup_nb.models.tiny.train import image_probabilities, parse_oversample


def test_oversample_parses_word_factor_pairs():
    assert parse_oversample(["cone=2", "pyramid=1.5"]) == {"cone": 2.0, "pyramid": 1.5}
    assert parse_oversample([]) == {}


@pytest.mark.parametrize("item, message", [
    ("teapot=2", "one of"),
    ("cone", "WORD=FACTOR"),
    ("cone=0", "positive"),
    ("cone=many", "positive"),
])
def test_oversample_rejects_bad_items_naming_them(item, message):
    with pytest.raises(ValueError, match=message) as error:
        parse_oversample([item])
    assert repr(item) in str(error.value)


def test_image_probabilities_draw_an_oversampled_word_that_many_times_as_often():
    specs = all_specs()
    spec_ids = np.repeat(np.arange(len(specs)), 3)
    assert image_probabilities(spec_ids, {}) is None
    p = image_probabilities(spec_ids, {"cone": 2.0})
    assert p.shape == spec_ids.shape and np.isclose(p.sum(), 1.0)
    cone = np.array([specs[s].word == "cone" for s in spec_ids])
    assert cone.any() and (~cone).any()
    np.testing.assert_allclose(p[cone], 2 * p[~cone][0])
    np.testing.assert_allclose(p[~cone], p[~cone][0])
