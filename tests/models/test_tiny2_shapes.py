"""The second shape world: attachments, captions and their tokens."""
import numpy as np
import pytest

from meshup_nb.models.tiny.shapes import MODIFIER_WORDS, OBJECT_WORDS
from meshup_nb.models.tiny.shapes import shape_mesh as body_mesh
from meshup_nb.models.tiny.text import SUFFIX, WordTokenizer
from meshup_nb.models.tiny.text import default_vocabulary as today_vocabulary
from meshup_nb.models.tiny2 import Tiny2Config, default_vocabulary
from meshup_nb.models.tiny2.shapes import (
    ATTACHMENT_PLACES,
    Shape2Spec,
    all_specs,
    attachment_axes,
    attachment_radius,
    shape_mesh,
)
from meshup_nb.models.tiny2.train import sample_captions, sample_spec


def test_every_caption_is_distinct_and_reads_as_english():
    specs = all_specs()
    n_attachments = 1 + sum(len(p) for p in ATTACHMENT_PLACES.values())
    assert len(specs) == len(OBJECT_WORDS) * (1 + len(MODIFIER_WORDS)) * n_attachments
    captions = [s.caption() for s in specs]
    assert len(set(captions)) == len(captions)
    assert Shape2Spec("sphere", None, "spike", "top").caption() == "a sphere with a spike on top"
    assert Shape2Spec("cube", "tall", "bump", "side").caption() == "a tall cube with a bump on the side"
    assert Shape2Spec("cone", None, "horns", "top").caption() == "a cone with horns"
    assert Shape2Spec("star", "flat").caption() == "a flat star"


def test_every_caption_fits_the_tokenizer_and_todays_ids_are_kept():
    config = Tiny2Config()
    vocab = default_vocabulary()
    assert vocab[: len(today_vocabulary())] == today_vocabulary()
    tok = WordTokenizer(vocab, max_length=config.max_length)
    today = WordTokenizer(today_vocabulary(), max_length=config.max_length)
    for spec in all_specs():
        ids = tok.encode(spec.caption() + SUFFIX)
        assert tok.decode(ids) == spec.caption() + SUFFIX
    assert tok.encode("a twisted cube, a 3d rendering") == today.encode("a twisted cube, a 3d rendering")


@pytest.mark.parametrize("kwargs, message", [
    (dict(word="teapot"), "teapot"),
    (dict(word="cube", modifier="huge"), "huge"),
    (dict(word="cube", attachment="wing", place="top"), "wing"),
    (dict(word="cube", attachment="horns", place="side"), "side"),
    (dict(word="cube", place="top"), "without an attachment"),
])
def test_bad_specs_are_refused_naming_the_value(kwargs, message):
    with pytest.raises(ValueError, match=message):
        Shape2Spec(**kwargs)


@pytest.mark.parametrize("attachment, place", [("spike", "top"), ("bump", "side"), ("horns", "top")])
def test_an_attachment_raises_the_surface_only_near_its_axes(attachment, place):
    rng = np.random.default_rng(0)
    d = rng.normal(size=(4000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    base = np.ones(len(d))
    axes = attachment_axes(attachment, place)
    r = attachment_radius(d, base, attachment, axes)
    near = np.max(d @ np.stack(axes).T, axis=1)  # cosine to the closest axis
    assert np.all(r >= base)
    assert r[near > np.cos(0.05)].min() > 1.2  # raised on the axis
    assert np.allclose(r[near < np.cos(0.7)], 1.0)  # untouched away from it
    if place == "top":
        assert all(a[1] > 0.7 for a in axes)
    else:
        assert abs(axes[0][1]) < 0.1


def test_horns_are_a_symmetric_pair_and_a_spike_on_top_makes_the_shape_taller_than_wide():
    left, right = attachment_axes("horns", "top")
    np.testing.assert_allclose(left[1], right[1])
    np.testing.assert_allclose(left[[0, 2]], -right[[0, 2]], atol=1e-12)
    V, F = shape_mesh(Shape2Spec("sphere", None, "spike", "top"), subdivisions=3)
    V0, F0 = body_mesh("sphere", subdivisions=3)
    np.testing.assert_array_equal(F, F0)  # the icosphere's connectivity, as every shape
    # normalised to half-extent 1: the spike's extra height squeezes the sphere sideways
    assert np.ptp(V[:, 1]) == pytest.approx(2.0)
    assert np.ptp(V[:, 0]) < 0.8 * np.ptp(V0[:, 0])


def test_sampled_specs_are_bare_at_the_stated_share_and_captions_drop_attachments_at_their_rate():
    rng = np.random.default_rng(0)
    specs = [sample_spec(rng) for _ in range(3000)]
    bare = np.mean([s.attachment is None for s in specs])
    assert bare == pytest.approx(0.4, abs=0.03)
    index = {s: i for i, s in enumerate(all_specs())}
    ids = np.array([index[s] for s in specs if s.attachment is not None])
    caps = sample_captions(ids, np.random.default_rng(1), dropout=0.0, modifier_drop=0.0, attachment_drop=0.2)
    unmentioned = np.mean([" with " not in c for c in caps])
    assert unmentioned == pytest.approx(0.2, abs=0.03)
    caps = sample_captions(ids[:500], np.random.default_rng(1), dropout=1.0, modifier_drop=0.0, attachment_drop=0.0)
    assert caps == [""] * 500
