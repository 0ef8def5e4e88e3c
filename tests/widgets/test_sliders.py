"""Weight sliders hold valid BSD weights only; the blending branch's remainder is shown."""
import pytest

from meshup_nb.guidance.bsd import validate_weights
from meshup_nb.widgets import WeightSliders


def test_defaults_are_equal_shares_with_no_remainder():
    s = WeightSliders(["cube", "cone"])
    assert s.weights == [0.5, 0.5] and s.remainder == 0.0


def test_a_slider_stops_at_the_budget_the_others_leave():
    s = WeightSliders(["cube", "cone", "star"], [0.2, 0.3, 0.1])
    assert s.set(0, 0.9) == [0.6, 0.3, 0.1]
    assert s.remainder == 0.0
    s.set(1, 0.05)
    assert s.weights == [0.6, 0.05, 0.1] and s.remainder == 0.25
    assert "0.25" in s.remainder_label.value and "blending branch" in s.remainder_label.value


def test_user_drags_on_the_widget_are_constrained_too():
    seen = []
    s = WeightSliders(["cube", "cone"], [0.7, 0.3], on_change=seen.append)
    s.sliders[1].value = 0.8  # as the frontend would set it
    assert s.sliders[1].value == 0.3 and seen[-1] == [0.7, 0.3]
    s.sliders[0].value = 0.1
    assert seen[-1] == [0.1, 0.3] and s.remainder == 0.6


def test_every_reachable_state_is_valid():
    s = WeightSliders(["a", "b", "c"], [0.0, 0.0, 0.0])
    for i, v in [(0, 0.37), (1, 0.99), (2, 0.5), (0, 0.0), (2, 1.0), (1, 0.33), (0, 0.67)]:
        w = s.set(i, v)
        validate_weights(w, 3)
        assert min(w) >= 0 and sum(w) <= 1 + 1e-9


def test_total_one_mode_shares_the_rest_in_proportion():
    s = WeightSliders(["a", "b", "c"], [0.5, 0.3, 0.2], total="one")
    w = s.set(0, 0.0)
    assert w == [0.0, 0.6, 0.4]
    w = s.set(2, 1.0)
    assert w == [0.0, 0.0, 1.0]
    w = s.set(2, 0.5)
    assert w == [0.25, 0.25, 0.5]  # nothing held: the rest is shared equally
    assert abs(sum(s.set(1, 0.33)) - 1.0) < 1e-9


def test_rounding_never_leaves_the_valid_set():
    s = WeightSliders(["a", "b", "c"], [1 / 3, 1 / 3, 1 / 3])
    assert sum(s.weights) <= 1.0
    s = WeightSliders(["a", "b", "c"], [1 / 3, 1 / 3, 1 / 3], total="one")
    assert abs(sum(s.weights) - 1.0) < 1e-12


def test_invalid_weights_are_refused():
    with pytest.raises(ValueError, match="sum to"):
        WeightSliders(["a", "b"], [0.8, 0.5])
    with pytest.raises(ValueError, match="non-negative"):
        WeightSliders(["a", "b"], [-0.1, 0.5])
    s = WeightSliders(["a", "b"])
    with pytest.raises(ValueError, match="sum to"):
        s.set_weights([0.9, 0.9])
    with pytest.raises(IndexError):
        s.set(2, 0.1)


def test_muting_under_a_budget_gives_the_weight_to_the_source():
    s = WeightSliders(["a", "b", "c"], [0.2, 0.3, 0.1], mutable=True)
    assert s.mute(1) == [0.2, 0.0, 0.1] and s.remainder == 0.7
    assert s.sliders[1].disabled and s.mute_buttons[1].value
    s.sliders[1].value = 0.4  # a muted slider does not move
    assert s.weights == [0.2, 0.0, 0.1]
    assert s.set(0, 0.9) == [0.9, 0.0, 0.1]  # the budget: the muted one holds nothing
    with pytest.raises(ValueError, match="muted concepts \\['b'\\]"):
        s.set_weights([0.2, 0.2, 0.2])
    s.mute_buttons[1].value = False  # the toggle unmutes
    assert not s.sliders[1].disabled and s.set(0, 0.5) == [0.5, 0.0, 0.1] and s.set(1, 0.3) == [0.5, 0.3, 0.1]


def test_muting_on_the_plane_renormalises_the_others_and_keeps_one_unmuted():
    s = WeightSliders(["a", "b", "c"], [0.2, 0.5, 0.3], total="one")
    assert s.mute(1) == [0.4, 0.0, 0.6]
    assert s.mute(0) == [0.0, 0.0, 1.0]
    with pytest.raises(ValueError, match="cannot mute c: the weights must sum to 1"):
        s.mute(2)
    assert s.set(2, 0.3) == [0.0, 0.0, 1.0]  # the only unmuted concept holds all the weight
    assert s.mute(1, False) == [0.0, 0.0, 1.0] and s.set(1, 0.4) == [0.0, 0.4, 0.6]


def test_set_weights_can_move_the_sliders_without_telling_the_observers():
    seen = []
    s = WeightSliders(["a", "b"], [0.5, 0.5], total="one", on_change=seen.append)
    assert s.set_weights([0.123, 0.877], notify=False) == [0.12, 0.88] and seen == []
    s.set_weights([0.3, 0.7])
    assert seen == [[0.3, 0.7]]
