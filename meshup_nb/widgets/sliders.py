"""Weight sliders that can only hold valid blend weights.

"at_most_one" (BSD weights, the default): every weight >= 0 and sum <= 1; the blending branch
(null prompt, i.e. the source itself) keeps 1 - sum. A slider moved past the budget the others
leave stops at the budget. "one" (a blend-space plane whose keyframes sum to 1): the other
sliders give way in proportion so the sum stays exactly 1.

Muting a concept disables its slider at weight 0 until it is unmuted. Where its weight goes is
what the weights' set requires: with "one" the other unmuted sliders share it in proportion to
what they hold (renormalised, as a blend field over the keyframes' simplex needs); with
"at_most_one" the blending branch (the source) takes it and the others stay as they are.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence

from meshup_nb.guidance.bsd import validate_weights

__all__ = ["WeightSliders", "TOTALS"]

TOTALS = ("at_most_one", "one")


class WeightSliders:
    """One slider per concept.

    names : concept labels; weights : initial values (default: equal shares summing to 1).
    total : "at_most_one" | "one" (see the module docstring).
    step : slider resolution; values are kept rounded to it so that sums like 0.7 + 0.3 stay 1.
    on_change : called with the new weight list after every accepted change.
    mutable : a mute toggle beside each slider (``mute(i)`` works either way).
    """

    def __init__(self, names: Sequence[str], weights: Sequence[float] | None = None, *, total: str = "at_most_one",
                 step: float = 0.01, on_change: Callable[[list[float]], None] | None = None, mutable: bool = False):
        import ipywidgets as w

        self.names = [str(n) for n in names]
        if not self.names:
            raise ValueError("WeightSliders needs at least one concept name")
        if total not in TOTALS:
            raise ValueError(f"total must be one of {TOTALS}, got {total!r}")
        if not 0 < step <= 0.5:
            raise ValueError(f"slider step must be in (0, 0.5], got {step}")
        self.total = total
        self.step = float(step)
        self._decimals = max(0, len(f"{step:.10f}".rstrip("0").split(".")[1]))
        n = len(self.names)
        weights = [1.0 / n] * n if weights is None else [float(x) for x in weights]
        validate_weights(weights, n)
        if total == "one" and abs(sum(weights) - 1.0) > 1e-6:
            raise ValueError(f"weights {weights} must sum to 1 for total='one' (they sum to {sum(weights):.6g})")
        self._callbacks: list[Callable[[list[float]], None]] = [on_change] if on_change else []
        self._busy = False
        self.muted: set[int] = set()
        self.sliders = [
            w.FloatSlider(value=x, min=0.0, max=1.0, step=self.step, description=name,
                          continuous_update=True, readout_format=f".{self._decimals}f")
            for name, x in zip(self.names, self._fit(weights))
        ]
        for i, s in enumerate(self.sliders):
            s.observe(lambda change, i=i: self._moved(i, change["new"]), names="value")
        self.remainder_label = w.HTML()
        self._update_label()
        self.mute_buttons = []
        rows = self.sliders
        if mutable:
            self.mute_buttons = [w.ToggleButton(value=False, icon="volume-off", tooltip=f"mute {name}",
                                                layout=w.Layout(width="36px")) for name in self.names]
            for i, b in enumerate(self.mute_buttons):
                b.observe(lambda change, i=i: self._toggled(i, change["new"]), names="value")
            rows = [w.HBox([s, b]) for s, b in zip(self.sliders, self.mute_buttons)]
        self.widget = w.VBox([*rows, self.remainder_label])

    # ------------------------------------------------------------------ values
    @property
    def weights(self) -> list[float]:
        """The current weights (valid BSD weights by construction)."""
        return validate_weights([float(s.value) for s in self.sliders], len(self.sliders))

    @property
    def remainder(self) -> float:
        """1 - sum(w): the blending branch's (the source's) own share."""
        return max(0.0, self._round(1.0 - sum(s.value for s in self.sliders)))

    def observe(self, callback: Callable[[list[float]], None]) -> None:
        self._callbacks.append(callback)

    def set(self, index: int, value: float) -> list[float]:
        """Move one slider as a user would (the constraint applies); returns the weights."""
        self._check_index(index)
        if index in self.muted and value != 0:
            raise ValueError(f"{self.names[index]} is muted (weight 0); unmute it first (mute({index}, False))")
        self.sliders[index].value = float(value)
        return self.weights

    def set_weights(self, weights: Sequence[float], *, notify: bool = True) -> list[float]:
        """Set all weights at once (must already be valid; a muted concept's must be 0).
        notify=False moves the sliders without calling the observers (a caller that shows these
        weights itself, unrounded)."""
        weights = validate_weights([float(x) for x in weights], len(self.sliders))
        if self.total == "one" and abs(sum(weights) - 1.0) > 1e-6:
            raise ValueError(f"weights {weights} must sum to 1 for total='one'")
        loud = [self.names[i] for i in sorted(self.muted) if weights[i] > 1e-9]
        if loud:
            raise ValueError(f"weights {weights} give muted concepts {loud} a weight; unmute them first or give them 0")
        self._busy = True
        try:
            for s, x in zip(self.sliders, self._fit(weights)):
                s.value = x
        finally:
            self._busy = False
        if notify:
            self._changed()
        else:
            self._update_label()
        return self.weights

    def mute(self, index: int, muted: bool = True) -> list[float]:
        """Mute (or unmute) concept ``index``: its slider is disabled at 0 and its weight goes
        where the module docstring says; an unmuted slider comes back at 0. Returns the weights."""
        self._check_index(index)
        if bool(muted) == (index in self.muted):
            return self.weights
        if muted:
            others = self._free([index])
            if self.total == "one" and not others:
                raise ValueError(f"cannot mute {self.names[index]}: the weights must sum to 1 and every other "
                                 f"concept is muted; unmute another first")
            self.muted.add(index)
            self._busy = True
            try:
                self.sliders[index].value = 0.0
                if self.total == "one":
                    self._share_rest(others, 1.0)
            finally:
                self._busy = False
        else:
            self.muted.discard(index)
        self.sliders[index].disabled = bool(muted)
        if self.mute_buttons and self.mute_buttons[index].value != bool(muted):
            self.mute_buttons[index].value = bool(muted)  # its observer finds nothing left to do
        self._changed()
        return self.weights

    def _toggled(self, index: int, muted: bool) -> None:
        try:
            self.mute(index, muted)
        except ValueError as exc:  # the toggle has nowhere to raise to: undo it and say why
            self.mute_buttons[index].value = index in self.muted
            self.remainder_label.value = f"<span style='color:#c00'>{exc}</span>"

    def _check_index(self, index: int) -> None:
        if not 0 <= index < len(self.sliders):
            raise IndexError(f"slider index {index} out of range for {len(self.sliders)} concepts {self.names}")

    def _free(self, besides: Sequence[int]) -> list[int]:
        """The unmuted sliders other than ``besides``."""
        return [i for i in range(len(self.sliders)) if i not in besides and i not in self.muted]

    # ------------------------------------------------------------------ constraint
    def _round(self, x: float) -> float:
        return round(float(x), self._decimals)

    def _fit(self, weights: list[float]) -> list[float]:
        """Round to the slider step without leaving the valid set: the rounding excess (or, for
        total='one', the shortfall) is settled on the largest weight."""
        values = [self._round(x) for x in weights]
        k = max(range(len(values)), key=values.__getitem__)
        excess = self._round(sum(values) - 1.0)
        if excess > 0 or (self.total == "one" and excess != 0):
            values[k] = self._round(values[k] - excess)
        return values

    def _moved(self, index: int, value: float) -> None:
        if self._busy:
            return
        self._busy = True
        try:
            value = min(max(self._round(value), 0.0), 1.0)
            others = self._free([index])
            if index in self.muted:
                self.sliders[index].value = 0.0
                return
            if self.total == "one" and not others:  # the only unmuted concept holds all the weight
                self.sliders[index].value = 1.0
            elif self.total == "at_most_one":
                budget = self._round(1.0 - sum(self.sliders[i].value for i in others))
                value = min(value, budget)
                self.sliders[index].value = value
            else:
                self.sliders[index].value = value
                self._share_rest(others, self._round(1.0 - value))
        finally:
            self._busy = False
        self._changed()

    def _share_rest(self, others: list[int], rest: float) -> None:
        """Give the others ``rest`` in proportion to what they hold (equally if they hold nothing)."""
        if not others:
            return
        held = [self.sliders[i].value for i in others]
        total = sum(held)
        shares = [h / total for h in held] if total > 0 else [1.0 / len(others)] * len(others)
        values = [self._round(rest * s) for s in shares]
        values[-1] = self._round(rest - sum(values[:-1]))  # rounding leftovers go to the last slider
        if values[-1] < 0:  # can only happen by a rounding step; take it from the largest
            k = max(range(len(values)), key=values.__getitem__)
            values[k] = self._round(values[k] + values[-1])
            values[-1] = 0.0
        for i, x in zip(others, values):
            self.sliders[i].value = x

    def _changed(self) -> None:
        self._update_label()
        weights = self.weights
        for callback in list(self._callbacks):
            callback(weights)

    def _update_label(self) -> None:
        rest = self.remainder
        if self.total == "one":
            text = "weights sum to 1 (a point on the keyframes' plane)"
        else:
            text = f"blending branch (null prompt: keeps the source) <b>{rest:.{self._decimals}f}</b>"
        width = int(round(100 * rest))
        bar = (f"<div style='display:inline-block;width:120px;height:9px;border:1px solid #888;vertical-align:middle'>"
               f"<div style='width:{width}%;height:100%;background:#888'></div></div>")
        self.remainder_label.value = f"{bar} {text}"

    def _ipython_display_(self) -> None:
        from IPython.display import display

        display(self.widget)

    def __repr__(self) -> str:
        pairs = ", ".join(f"{n}={s.value:.{self._decimals}f}" for n, s in zip(self.names, self.sliders))
        return f"WeightSliders({pairs}; remainder {self.remainder:.{self._decimals}f})"
