"""Word-level tokenizer and the small text encoder of the bundled model."""
from __future__ import annotations

import re
from collections.abc import Sequence

import torch
from torch import nn

from meshup_nb.models.tiny.shapes import MODIFIER_WORDS, OBJECT_WORDS
from meshup_nb.prompts import PROMPT_SUFFIX

PAD = "<pad>"
SUFFIX = PROMPT_SUFFIX  # the official MeshUp code appends this to every target prompt
N_RESERVED = 16  # unused slots for textual inversion / DreamBooth tokens: <concept0> ... <concept15>
_FILLER = ("a", "an", "3d", "rendering", ",")
_WORD_RE = re.compile(r"<[a-z0-9_\-]+>|[a-z0-9]+|,")


def default_vocabulary() -> list[str]:
    return [PAD, *_FILLER, *OBJECT_WORDS, *MODIFIER_WORDS, *(f"<concept{i}>" for i in range(N_RESERVED))]


class WordTokenizer:
    """Splits a caption into known words; the null prompt "" is all padding.

    Unknown words raise ValueError with the vocabulary, because a silently dropped word would make
    the denoiser guide towards something other than what the user typed.
    """

    def __init__(self, vocabulary: Sequence[str], max_length: int = 12):
        self.vocabulary = list(vocabulary)
        if self.vocabulary[0] != PAD:
            raise ValueError(f"the first vocabulary entry must be {PAD!r}, got {self.vocabulary[0]!r}")
        self.index = {w: i for i, w in enumerate(self.vocabulary)}
        if len(self.index) != len(self.vocabulary):
            raise ValueError("the vocabulary has duplicate entries")
        self.max_length = max_length

    @property
    def reserved_tokens(self) -> list[str]:
        return [w for w in self.vocabulary if w.startswith("<concept")]

    def words(self, text: str) -> list[str]:
        return _WORD_RE.findall(text.lower())

    def encode(self, text: str) -> list[int]:
        words = self.words(text)
        unknown = [w for w in words if w not in self.index]
        if unknown:
            known = ", ".join(w for w in self.vocabulary if w != PAD)
            raise ValueError(
                f"the bundled model does not know the word(s) {unknown} in {text!r}. "
                f"Its vocabulary is: {known}. Use DeepFloyd IF or Stable Diffusion for open vocabulary, "
                f"or learn a new concept token with textual inversion."
            )
        if len(words) > self.max_length:
            raise ValueError(
                f"{text!r} has {len(words)} tokens; the bundled model reads at most {self.max_length}"
            )
        return [self.index[w] for w in words] + [0] * (self.max_length - len(words))

    def decode(self, ids: Sequence[int]) -> str:
        text = " ".join(self.vocabulary[i] for i in ids if i != 0)
        return text.replace(" ,", ",")

    def __call__(self, texts: Sequence[str]) -> torch.Tensor:
        """texts : list of B captions -> (B, max_length) long token ids."""
        if isinstance(texts, str):
            texts = [texts]
        return torch.tensor([self.encode(t) for t in texts], dtype=torch.long)


class TinyTextEncoder(nn.Module):
    """Token + position embeddings and a two-layer pre-norm transformer: (B,L) ids -> (B,L,D).

    Callable on captions directly (the denoiser's TextEncoder protocol): encoder(["a cube"]).
    """

    def __init__(self, tokenizer: WordTokenizer, dim: int = 64, layers: int = 2, heads: int = 4):
        super().__init__()
        self.tokenizer = tokenizer
        self.embedding = nn.Embedding(len(tokenizer.vocabulary), dim)
        self.position = nn.Parameter(torch.zeros(tokenizer.max_length, dim))
        layer = nn.TransformerEncoderLayer(
            dim, heads, dim_feedforward=2 * dim, dropout=0.0, batch_first=True, norm_first=True
        )
        self.transformer = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(dim)
        nn.init.normal_(self.embedding.weight, std=0.02)
        nn.init.normal_(self.position, std=0.02)

    @property
    def dim(self) -> int:
        return self.embedding.embedding_dim

    def embed_ids(self, ids: torch.Tensor) -> torch.Tensor:
        """ids : (B,L) long token ids -> (B,L,D) text embeddings."""
        return self.norm(self.transformer(self.embedding(ids) + self.position[None, : ids.shape[1]]))

    def forward(self, prompts: Sequence[str] | torch.Tensor) -> torch.Tensor:
        if isinstance(prompts, torch.Tensor):
            ids = prompts
        else:
            ids = self.tokenizer(prompts)
        return self.embed_ids(ids.to(self.embedding.weight.device))
