"""The training script's sampling helpers (the training loop itself is exercised by retraining)."""
import numpy as np
import pytest

from meshup_nb.models.tiny.shapes import all_specs
from meshup_nb.models.tiny.train import SUFFIX, image_probabilities, main, parse_oversample, sample_captions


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


@pytest.mark.parametrize("modifier_drop", [0.0, 0.3, 1.0])
def test_sample_captions_drop_the_modifier_at_the_requested_rate(modifier_drop):
    specs = all_specs()
    modified = [s for s, spec in enumerate(specs) if spec.modifier]
    spec_ids = np.repeat(np.array(modified), 400)
    captions = sample_captions(spec_ids, np.random.default_rng(0), dropout=0.0, modifier_drop=modifier_drop)
    bare = [c.removesuffix(SUFFIX) == f"a {specs[s].word}" for c, s in zip(captions, spec_ids)]
    kept = [c.removesuffix(SUFFIX) == specs[s].caption() for c, s in zip(captions, spec_ids)]
    assert all(b != k for b, k in zip(bare, kept))
    assert np.mean(bare) == pytest.approx(modifier_drop, abs=0.03)


def test_modifier_drop_outside_zero_one_is_refused_before_training(capsys):
    with pytest.raises(SystemExit):
        main(["--modifier-drop", "1.5"])
    assert "--modifier-drop 1.5" in capsys.readouterr().err
