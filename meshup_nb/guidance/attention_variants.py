"""Attention variants: one guidance processor class per kind of diffusers attention module.

A variant is a :class:`ControlledAttnProcessor` subclass, written the diffusers way (one processor
class per attention flavour, called as ``processor(attn, hidden_states, encoder_hidden_states,
attention_mask, ...)``). It declares

* ``matches(module, name)``: whether it handles this attention module of the denoiser;
* ``kinds`` and ``layer_kind(module)``: what such a layer is. "self": the keys are the image;
  "cross": the keys are the text; "joint": one softmax over text and image keys. The kind decides
  what the layer supports (:data:`KIND_OPERATIONS`): every kind blends, text keys can be masked,
  image keys captured;
* ``attention_inputs(attn, tokens, encoder_hidden_states)``: the image queries, keys and values in
  the (N, heads, L, d) layout, text keys first; the recorders (:class:`AttentionRecorder`) read
  attention probabilities through it too;
* ``__call__``: the stock processor's semantics, with ``M V`` computed by ``self._attend`` (masks
  and captures) and the output projection applied by ``self._project`` (blending).

:data:`ATTENTION_VARIANTS` holds them, the newest registration first; :func:`attention_variant`
picks the first that matches a module, and a module none matches is an error rather than a guess.
A new variant (SD3's joint attention, say) is one subclass and ``ATTENTION_VARIANTS.register(cls)``;
:func:`meshup_nb.guidance.attention.install_attention` then installs it wherever it matches.
"""
from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar, Generic, NamedTuple, TypeVar

import torch
import torch.nn.functional as F
from diffusers.models.attention_processor import Attention
from torch import nn

if TYPE_CHECKING:
    from meshup_nb.guidance.attention import AttentionControl

KIND_OPERATIONS = {
    "self": frozenset({"blend", "capture"}),
    "cross": frozenset({"blend", "mask"}),
    "joint": frozenset({"blend", "mask", "capture"}),
}

T = TypeVar("T")


class UnsupportedAttentionError(ValueError):
    """An attention layer that no registered variant handles."""


class Registry(Generic[T]):
    """An ordered registry of extensions; the newest registration is tried first."""

    def __init__(self, what: str, builtins: Iterable[T]):
        self.what, self._items = what, list(builtins)

    def register(self, item: T) -> T:
        """Put ``item`` in front of the others (registering it again moves it there); returns it,
        so it works as a class decorator. Lasts for the process: :meth:`scoped` for a block only."""
        if item in self._items:
            self._items.remove(item)
        self._items.insert(0, item)
        return item

    def unregister(self, item: T) -> None:
        if item not in self._items:
            raise ValueError(f"{self.what} {_label(item)} is not registered; registered: {[_label(i) for i in self]}")
        self._items.remove(item)

    @contextmanager
    def scoped(self, *items: T) -> Iterator[None]:
        """Register ``items`` for the block only: on exit (also on error) the registry is as before."""
        saved = list(self._items)
        try:
            for item in items:
                self.register(item)
            yield
        finally:
            self._items[:] = saved

    def __iter__(self) -> Iterator[T]:
        return iter(tuple(self._items))

    def __contains__(self, item) -> bool:
        return item in self._items

    def __repr__(self) -> str:
        return f"Registry({self.what!r}, {[_label(i) for i in self]})"


def _label(item) -> str:
    return getattr(item, "__qualname__", None) or getattr(item, "name", None) or repr(item)


class AttentionInputs(NamedTuple):
    """query (N,heads,Lq,d) of the image tokens; key, value (N,heads,Lk,d) with the n_text text
    keys first (0 where the layer has none)."""

    query: torch.Tensor
    key: torch.Tensor
    value: torch.Tensor
    n_text: int


class ControlledAttnProcessor:
    """Base of the guidance processors: stock attention that also blends / masks / captures as its
    :class:`~meshup_nb.guidance.attention.AttentionControl` says (module docstring: what a
    subclass declares).

    Attention runs in the stock (B, heads, L, d) layout through the fused
    ``scaled_dot_product_attention``, as the stock processors do: torch 2.13's CPU kernel is 3-8x
    slower per row on the (B*heads, L, d) layout of ``head_to_batch_dim`` (measured here at the
    bundled model's sizes).  Masks and captures touch only the rows (and, for captures, the
    query pixels) they concern, so a layer or a call without them costs what the stock one does.
    Outside ``control.call(...)`` it computes plain attention.
    """

    kinds: ClassVar[tuple[str, ...]] = ()

    def __init__(self, control: AttentionControl, name: str, kind: str):
        if kind not in self.kinds:
            raise ValueError(f"{type(self).__name__} handles layers of kind {self.kinds}, got {kind!r} for {name}")
        self.control, self.name, self.kind = control, name, kind
        self.do_blend, self.do_mask, self.do_capture = control.roles(name, kind)

    @classmethod
    def matches(cls, module: nn.Module, name: str) -> bool:
        raise NotImplementedError(f"{cls.__name__} must say which attention modules it handles (matches)")

    @classmethod
    def layer_kind(cls, module: nn.Module) -> str:
        raise NotImplementedError(f"{cls.__name__} must say what kind of layer a module is (layer_kind)")

    @classmethod
    def attention_inputs(cls, attn, tokens: torch.Tensor, encoder_hidden_states) -> AttentionInputs:
        """tokens (N,L,C): the layer's image tokens as the processor has them before any norm."""
        raise NotImplementedError(f"{cls.__name__} must give its queries, keys and values (attention_inputs)")

    def __call__(self, attn, hidden_states, encoder_hidden_states=None, attention_mask=None, temb=None, **kwargs):
        raise NotImplementedError(f"{type(self).__name__} must implement the processor call")

    def _project(self, attn, phi: torch.Tensor) -> torch.Tensor:
        """The output projection, with the blending branch's rows blended after it (attention.py's
        module docstring says why after)."""
        out = attn.to_out[0](phi)
        if self.do_blend and self.control.active:
            out = self.control.blend(self.name, out, spatial=True)
        return attn.to_out[1](out)

    def _attend(self, attn, query, key, value, bias, n_text: int) -> torch.Tensor:
        """M V (N,heads,Lq,d) from :class:`AttentionInputs`, with the masks of this call applied
        and its captured rows recorded."""
        control, joint = self.control, self.kind == "joint"
        masked, captures = [], []
        if control.active and (self.do_mask or self.do_capture):
            hw = control.layer_grid(self.name, query.shape[2])
            if self.do_mask and n_text > 0:
                masked = control.mask_segments(hw, query.device)
            if self.do_capture:
                captures = control.capture_targets(self.name, hw)
        slice_heads = max(1, attn.heads // 2) if control.attention_slice == "auto" else None
        # the kernel's own default 1/sqrt(d) where attn.scale is that (stock: bit for bit)
        scale = None if attn.scale == query.shape[-1] ** -0.5 else attn.scale
        if masked and joint:
            phi = _joint_masked(query, key, value, bias, masked, n_text, scale, slice_heads)
        else:
            phi = _sdpa(query, key, value, bias, scale, slice_heads)
            if masked:
                # a separate softmax over text keys only: probabilities times a per-pixel mask,
                # not renormalised, is the read-out times the mask (mask constant along a row)
                pieces, last = [], 0
                for row, stop, m in masked:
                    pieces += [phi[last:row], phi[row:stop] * m[:, None, :, None].to(phi.dtype)]
                    last = stop
                phi = torch.cat(pieces + [phi[last:]])
        for row, image, pix in captures:
            self._capture(attn, query[row], key[row], None if bias is None else bias[row], image, pix, n_text)
        return phi

    def _capture(self, attn, query, key, bias, image, pix, n_text):
        """Self-attention rows (P, Lk) of one image's pixels pix (P,), averaged over heads; only
        those P queries are scored.  query (heads,Lq,d), key (heads,Lk,d)."""
        index = pix.clamp(min=0).to(query.device)
        q = query[:, index]
        b = None if bias is None else bias.expand(query.shape[0], query.shape[1], key.shape[1])[:, index]
        probs = _attention_probs(attn, q, key, b)
        if self.kind == "joint":
            # the image->image block renormalised: independent of the text logits, so of masks too
            probs = probs[..., n_text:]
            probs = probs / probs.sum(-1, keepdim=True)
        rows = probs.float().sum(0) / attn.heads
        rows[(pix < 0).to(rows.device)] = 0.0
        self.control.add_capture(self.name, image, rows)


class ControlledAttnProcessor2_0(ControlledAttnProcessor):
    """diffusers' ``AttnProcessor2_0`` semantics (0.43): SD-style separate attention, ``attn1``
    "self" and ``attn2`` "cross"."""

    kinds = ("self", "cross")

    @classmethod
    def matches(cls, module, name):
        return isinstance(module, Attention) and module.added_kv_proj_dim is None

    @classmethod
    def layer_kind(cls, module):
        return "cross" if module.is_cross_attention else "self"

    @classmethod
    def attention_inputs(cls, attn, tokens, encoder_hidden_states):
        if attn.group_norm is not None:
            tokens = attn.group_norm(tokens.transpose(1, 2)).transpose(1, 2)
        query = attn.to_q(tokens)
        n_text = 0 if encoder_hidden_states is None else encoder_hidden_states.shape[1]
        if encoder_hidden_states is None:
            encoder_hidden_states = tokens
        elif attn.norm_cross:
            encoder_hidden_states = attn.norm_encoder_hidden_states(encoder_hidden_states)
        key, value = attn.to_k(encoder_hidden_states), attn.to_v(encoder_hidden_states)
        head_dim = key.shape[-1] // attn.heads
        query, key, value = (x.view(x.shape[0], -1, attn.heads, head_dim).transpose(1, 2) for x in (query, key, value))
        if attn.norm_q is not None:
            query = attn.norm_q(query)
        if attn.norm_k is not None:
            key = attn.norm_k(key)
        return AttentionInputs(query, key, value, n_text)

    def __call__(self, attn, hidden_states, encoder_hidden_states=None, attention_mask=None, temb=None, **kwargs):
        residual = hidden_states
        if attn.spatial_norm is not None:
            hidden_states = attn.spatial_norm(hidden_states, temb)
        input_ndim = hidden_states.ndim
        if input_ndim == 4:
            batch_size, channel, height, width = hidden_states.shape
            hidden_states = hidden_states.view(batch_size, channel, height * width).transpose(1, 2)
        batch_size, sequence_length, _ = (
            hidden_states.shape if encoder_hidden_states is None else encoder_hidden_states.shape
        )
        if attention_mask is not None:
            attention_mask = attn.prepare_attention_mask(attention_mask, sequence_length, batch_size)
            attention_mask = attention_mask.view(batch_size, attn.heads, -1, attention_mask.shape[-1])
        query, key, value, n_text = self.attention_inputs(attn, hidden_states, encoder_hidden_states)
        phi = self._attend(attn, query, key, value, attention_mask, n_text)
        phi = phi.transpose(1, 2).reshape(batch_size, -1, attn.heads * query.shape[-1]).to(query.dtype)
        hidden_states = self._project(attn, phi)
        if input_ndim == 4:
            hidden_states = hidden_states.transpose(-1, -2).reshape(batch_size, channel, height, width)
        if attn.residual_connection:
            hidden_states = hidden_states + residual
        return hidden_states / attn.rescale_output_factor


class ControlledAttnAddedKVProcessor2_0(ControlledAttnProcessor):
    """diffusers' ``AttnAddedKVProcessor2_0`` semantics (0.43), IF's attention: keys and values
    are ``[text; image]`` ("joint"), or the text only with ``only_cross_attention`` ("cross")."""

    kinds = ("cross", "joint")

    @classmethod
    def matches(cls, module, name):
        # SD3-style joint attention has added KV too, but also text queries (add_q_proj)
        return (isinstance(module, Attention) and module.added_kv_proj_dim is not None
                and getattr(module, "add_q_proj", None) is None)

    @classmethod
    def layer_kind(cls, module):
        return "cross" if module.only_cross_attention else "joint"

    @classmethod
    def attention_inputs(cls, attn, tokens, encoder_hidden_states):
        if encoder_hidden_states is None:
            encoder_hidden_states = tokens
        elif attn.norm_cross:
            encoder_hidden_states = attn.norm_encoder_hidden_states(encoder_hidden_states)
        tokens = attn.group_norm(tokens.transpose(1, 2)).transpose(1, 2)
        query = attn.head_to_batch_dim(attn.to_q(tokens), out_dim=4)
        text_key = attn.head_to_batch_dim(attn.add_k_proj(encoder_hidden_states), out_dim=4)
        text_value = attn.head_to_batch_dim(attn.add_v_proj(encoder_hidden_states), out_dim=4)
        if attn.only_cross_attention:
            return AttentionInputs(query, text_key, text_value, text_key.shape[2])
        key = torch.cat([text_key, attn.head_to_batch_dim(attn.to_k(tokens), out_dim=4)], dim=2)
        value = torch.cat([text_value, attn.head_to_batch_dim(attn.to_v(tokens), out_dim=4)], dim=2)
        return AttentionInputs(query, key, value, text_key.shape[2])

    def __call__(self, attn, hidden_states, encoder_hidden_states=None, attention_mask=None, temb=None, **kwargs):
        residual = hidden_states
        hidden_states = hidden_states.view(hidden_states.shape[0], hidden_states.shape[1], -1).transpose(1, 2)
        batch_size, sequence_length, _ = hidden_states.shape
        attention_mask = attn.prepare_attention_mask(attention_mask, sequence_length, batch_size, out_dim=4)
        query, key, value, n_text = self.attention_inputs(attn, hidden_states, encoder_hidden_states)
        phi = self._attend(attn, query, key, value, attention_mask, n_text)
        phi = phi.transpose(1, 2).reshape(batch_size, -1, residual.shape[1])
        hidden_states = self._project(attn, phi)
        hidden_states = hidden_states.transpose(-1, -2).reshape(residual.shape)
        return hidden_states + residual


ATTENTION_VARIANTS: Registry[type[ControlledAttnProcessor]] = Registry(
    "attention variant", [ControlledAttnAddedKVProcessor2_0, ControlledAttnProcessor2_0]
)


def attention_variant(module: nn.Module, name: str) -> type[ControlledAttnProcessor]:
    """The first registered variant that handles ``module`` (the layer ``name``)."""
    for variant in ATTENTION_VARIANTS:
        if variant.matches(module, name):
            return variant
    raise UnsupportedAttentionError(
        f"attention layer {name} ({type(module).__name__} with {type(getattr(module, 'processor', None)).__name__}) "
        f"matches no attention variant; register a ControlledAttnProcessor subclass for it with "
        f"meshup_nb.guidance.ATTENTION_VARIANTS.register"
    )


@dataclass(frozen=True)
class AttentionLayer:
    """One attention layer: name (processor key without ".processor"), its module, the variant that
    handles it, its kind and the processor it has now."""

    name: str
    module: nn.Module
    variant: type[ControlledAttnProcessor]
    kind: str
    processor: object

    @property
    def key(self) -> str:
        return f"{self.name}.processor"


def find_attention_layers(unet: nn.Module) -> list[AttentionLayer]:
    """Every attention layer of a diffusers model (``unet.attn_processors``), in its order."""
    modules = dict(unet.named_modules())
    layers = []
    for key, processor in unet.attn_processors.items():
        name = key.removesuffix(".processor")
        variant = attention_variant(modules[name], name)
        kind = variant.layer_kind(modules[name])
        if kind not in variant.kinds:
            raise ValueError(f"{variant.__qualname__} says layer {name} is {kind!r}, not one of its kinds {variant.kinds}")
        layers.append(AttentionLayer(name, modules[name], variant, kind, processor))
    return layers


def attention_layers(unet: nn.Module) -> dict[str, str]:
    """Attention layers of a diffusers model: name -> kind ("self", "cross" or "joint"; e.g. SD's
    ``attn1`` / ``attn2``, IF's added-KV attention over ``[text; image]``)."""
    return {layer.name: layer.kind for layer in find_attention_layers(unet)}


class AttentionRecorder:
    """Wraps a layer's own processor: hands ``record(probs, n_text)`` the probabilities
    (N,heads,Lq,Lk) of the layer's image queries (keys as :class:`AttentionInputs`, mask-free),
    then runs the wrapped processor, so the layer's output is unchanged."""

    def __init__(self, inner, variant: type[ControlledAttnProcessor], record: Callable[[torch.Tensor, int], None]):
        self.inner, self.variant, self.record = inner, variant, record

    def __call__(self, attn, hidden_states, encoder_hidden_states=None, attention_mask=None, temb=None, **kwargs):
        with torch.no_grad():
            tokens = hidden_states
            if tokens.ndim == 4:
                tokens = tokens.view(tokens.shape[0], tokens.shape[1], -1).transpose(1, 2)
            query, key, _, n_text = self.variant.attention_inputs(attn, tokens, encoder_hidden_states)
            probs = attn.get_attention_scores(query.flatten(0, 1), key.flatten(0, 1), None)
            self.record(probs.view(*query.shape[:2], *probs.shape[1:]), n_text)
        if temb is not None:
            kwargs["temb"] = temb
        return self.inner(attn, hidden_states, encoder_hidden_states=encoder_hidden_states,
                          attention_mask=attention_mask, **kwargs)


def _joint_masked(query, key, value, bias, masked, n_text, scale, slice_heads):
    """Joint attention where masked rows get log(mask) added to their text logits: the text part
    of the joint softmax times the mask, renormalised (attention.py's module docstring)."""
    pieces, last = [], 0

    def plain(lo, hi):
        if hi > lo:
            b = None if bias is None else bias[lo:hi]
            pieces.append(_sdpa(query[lo:hi], key[lo:hi], value[lo:hi], b, scale, slice_heads))

    for row, stop, m in masked:
        plain(last, row)
        # log(0) = -inf: a zero mask removes the text keys from the joint softmax
        log_m = torch.log(m).to(query.dtype)[:, None, :, None].expand(-1, 1, -1, n_text)
        text_bias = torch.cat([log_m, log_m.new_zeros(*log_m.shape[:3], key.shape[2] - n_text)], dim=-1)
        b = text_bias if bias is None else text_bias + bias[row:stop]
        pieces.append(_sdpa(query[row:stop], key[row:stop], value[row:stop], b, scale, slice_heads))
        last = stop
    plain(last, query.shape[0])
    return torch.cat(pieces)


def _sdpa(query, key, value, bias, scale, slice_heads):
    """Fused attention (N,heads,Lq,d); slice_heads: heads per call (attention slicing) or None."""
    if slice_heads is None or slice_heads >= query.shape[1]:
        return F.scaled_dot_product_attention(query, key, value, attn_mask=bias, scale=scale)
    out = []
    for lo in range(0, query.shape[1], slice_heads):
        hi = lo + slice_heads
        b = None if bias is None else (bias if bias.shape[1] == 1 else bias[:, lo:hi])
        out.append(F.scaled_dot_product_attention(query[:, lo:hi], key[:, lo:hi], value[:, lo:hi], attn_mask=b, scale=scale))
    return torch.cat(out, dim=1)


def _attention_probs(attn, query, key, bias):
    """``Attention.get_attention_scores``: query (n,Lq,d), key (n,Lk,d), bias None or (n,Lq,Lk)
    -> probabilities (n,Lq,Lk)."""
    dtype = query.dtype
    if attn.upcast_attention:
        query, key = query.float(), key.float()
    if bias is None:
        base = torch.empty(query.shape[0], query.shape[1], key.shape[1], dtype=query.dtype, device=query.device)
        scores = torch.baddbmm(base, query, key.transpose(-1, -2), beta=0, alpha=attn.scale)
    else:
        scores = torch.baddbmm(bias.to(query.dtype), query, key.transpose(-1, -2), beta=1, alpha=attn.scale)
    if attn.upcast_softmax:
        scores = scores.float()
    return scores.softmax(dim=-1).to(dtype)
