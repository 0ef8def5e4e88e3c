"""Learned tokens on a denoiser's text encoder: the slots they occupy and the base model's identity.

Textual inversion (inversion.py) and DreamBooth-LoRA (lora.py) both claim a token slot
(``claim_token``), write its embedding row, and record which base model it was learned on
(``model_fingerprint``); ``check_identity`` refuses to install it on another model.
"""
from __future__ import annotations

import hashlib

import torch
from torch import nn

from meshup_nb.guidance import Denoiser

__all__ = ["ModelMismatchError", "model_fingerprint", "check_identity", "token_id", "claim_token", "release_token",
           "init_vector"]


class ModelMismatchError(ValueError):
    """A learned embedding or adapter belongs to another base model than the one given."""


# ---- identity of the base model ----------------------------------------------------------------
def model_fingerprint(denoiser: Denoiser) -> str:
    """Short hex digest identifying the base model: the first text-encoder weights after the token
    table (never touched by learning tokens) and the UNet's input convolution, rounded to float16 so
    fp16 and fp32 loads of one model agree."""
    h = hashlib.sha256()
    enc = denoiser.text_encoder
    table = enc.embedding.weight
    h.update(type(enc).__name__.encode())
    h.update(str(table.shape[1]).encode())
    root = enc if isinstance(enc, nn.Module) else enc.model
    text = next((p for p in root.parameters() if p is not table), table[:0])
    unet = dict(denoiser.unet.named_parameters())
    conv = unet.get("conv_in.weight", next(iter(unet.values())))
    for p in (text, conv):
        h.update(p.detach().flatten()[:512].to("cpu", torch.float16).numpy().tobytes())
    return h.hexdigest()[:16]


def check_identity(denoiser: Denoiser, model: str | None, fingerprint: str, what: str) -> None:
    """ModelMismatchError unless ``fingerprint`` is ``denoiser``'s (``what``: the learned thing, for the message)."""
    mine = model_fingerprint(denoiser)
    if fingerprint != mine:
        raise ModelMismatchError(
            f"{what} was learned on model {model!r} (fingerprint {fingerprint}), but this denoiser is "
            f"{denoiser.name!r} (fingerprint {mine}). Learned tokens and adapters only mean something to "
            f"the model they were learned on: load that model, or learn the concept again on this one."
        )


# ---- token slots (claimed ones are recorded in ``denoiser.tokens``, {token: owner}) ------------
def token_id(denoiser: Denoiser, token: str) -> int:
    """The row of ``token`` in the text encoder's embedding table."""
    return denoiser.tokenizer.token_id(token)


def claim_token(denoiser: Denoiser, owner: str = "", token: str | None = None, init: str | None = None) -> str:
    """Reserve a token slot for a new concept and return the token ("<concept0>").

    Bundled model: the first free reserved ``<conceptK>`` (or ``token`` if it is a free reserved
    one). Hugging Face tokenizers: ``token`` (default the first ``<conceptK>`` not yet in the
    vocabulary) is added, the embedding table grows if it has no spare row, and the row starts at
    ``init``'s embedding (a word; None: the mean of the table).
    """
    registry = denoiser.tokens
    if token is not None and token != token.lower():
        raise ValueError(f"tokens must be lower case (the text encoders lower-case prompts), got {token!r}")
    if token is not None and token in registry:
        raise ValueError(f"token {token!r} is already claimed by {registry[token]!r}; release_token() it first")
    tokenizer = denoiser.tokenizer  # the profile's TokenizerAdapter
    reserved = tokenizer.reserved
    if reserved is not None:
        if token is None:
            free = [t for t in reserved if t not in registry]
            if not free:
                raise RuntimeError(
                    f"all {len(reserved)} reserved concept tokens of this model are claimed "
                    f"({', '.join(f'{t}: {o}' for t, o in registry.items())}); release_token() one or load a "
                    f"fresh denoiser"
                )
            token = free[0]
        else:
            tokenizer.add_token(token)  # raises unless it is a reserved slot
    else:
        if token is None:
            k = 0
            while tokenizer.knows(f"<concept{k}>") or f"<concept{k}>" in registry:
                k += 1
            token = f"<concept{k}>"
        _add_token(denoiser, token, init)
    registry[token] = owner or token
    return token


def _add_token(denoiser: Denoiser, token: str, init: str | None) -> None:
    """Add ``token`` to a growable vocabulary, its row starting at ``init``'s embedding."""
    enc = denoiser.text_encoder
    with torch.no_grad():
        start = init_vector(denoiser, init)  # before the table grows: its mean is of the model's own rows
    row = denoiser.tokenizer.add_token(token)
    with torch.no_grad():
        enc.embedding.weight[row] = start.to(enc.embedding.weight)
    denoiser.clear_cache()


def init_vector(denoiser: Denoiser, init: str | None) -> torch.Tensor:
    """(D,) the starting embedding of a new token: ``init``'s row (one known word), or the table's mean."""
    weight = denoiser.text_encoder.embedding.weight
    if init is None:
        return weight.detach().float().mean(0)
    ids = denoiser.tokenizer.ids(init, special=False)
    if len(ids) != 1:
        raise ValueError(f"init must be a single known word of the tokenizer, got {init!r} ({len(ids)} tokens)")
    return weight[ids[0]].detach().float().clone()


def release_token(denoiser: Denoiser, token: str) -> None:
    """Free a claimed token slot (its embedding row keeps its value until it is claimed again)."""
    registry = denoiser.tokens
    if token not in registry:
        raise KeyError(f"token {token!r} is not claimed; claimed: {sorted(registry)}")
    del registry[token]
