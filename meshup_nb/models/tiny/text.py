"""Word-level tokenizer and the small text encoder of the bundled model."""
from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from meshup_nb.models.tiny.shapes import MODIFIER_WORDS, OBJECT_WORDS
from meshup_nb.names import shorten
from meshup_nb.prompts import PROMPT_SUFFIX

PAD = "<pad>"
SUFFIX = PROMPT_SUFFIX  # the official MeshUp code appends this to every target prompt
N_RESERVED = 16  # unused slots for textual inversion / DreamBooth tokens: <concept0> ... <concept15>
FILLER = ("a", "an", "3d", "rendering", ",")
_WORD_PATTERN = r"<[a-z0-9_\-]+>|[a-z0-9]+|,"  # a <token>, a run of letters/digits, or a comma


def default_vocabulary() -> list[str]:
    return [PAD, *FILLER, *OBJECT_WORDS, *MODIFIER_WORDS, *(f"<concept{i}>" for i in range(N_RESERVED))]


def _fast_tokenizer(vocabulary: list[str], max_length: int):
    """A ``tokenizers`` WordLevel model in transformers' ``PreTrainedTokenizerFast``: lower-case,
    keep only the word pattern's matches (<token>, runs of a-z0-9, commas), look each up."""
    from tokenizers import Regex, Tokenizer, normalizers, pre_tokenizers
    from tokenizers.models import WordLevel
    from transformers import PreTrainedTokenizerFast

    # unk_token names no entry: unknown words are refused before the model sees them (WordTokenizer.encode)
    backend = Tokenizer(WordLevel({w: i for i, w in enumerate(vocabulary)}, unk_token=PAD + "unk"))
    backend.normalizer = normalizers.Lowercase()
    backend.pre_tokenizer = pre_tokenizers.Split(Regex(_WORD_PATTERN), behavior="removed", invert=True)
    return PreTrainedTokenizerFast(tokenizer_object=backend, pad_token=PAD, model_max_length=max_length,
                                   padding_side="right", clean_up_tokenization_spaces=True)


class WordTokenizer:
    """Splits a caption into known words; the null prompt "" is all padding.

    The work is done by a ``tokenizers`` WordLevel model wrapped in ``PreTrainedTokenizerFast``
    (``hf_tokenizer``, usable wherever transformers expects a tokenizer); this class adds the
    bundled model's contract: ids always padded to ``max_length``, and unknown words raise
    ValueError with the vocabulary, because a silently dropped word would make the denoiser guide
    towards something other than what the user typed.
    """

    def __init__(self, vocabulary: Sequence[str], max_length: int = 12):
        self.vocabulary = list(vocabulary)
        if self.vocabulary[0] != PAD:
            raise ValueError(f"the first vocabulary entry must be {PAD!r}, got {self.vocabulary[0]!r}")
        self.index = {w: i for i, w in enumerate(self.vocabulary)}
        if len(self.index) != len(self.vocabulary):
            raise ValueError("the vocabulary has duplicate entries")
        self.max_length = max_length
        self.hf_tokenizer = _fast_tokenizer(self.vocabulary, max_length)

    @property
    def reserved_tokens(self) -> list[str]:
        return [w for w in self.vocabulary if w.startswith("<concept")]

    def words(self, text: str) -> list[str]:
        backend = self.hf_tokenizer.backend_tokenizer
        return [w for w, _ in backend.pre_tokenizer.pre_tokenize_str(backend.normalizer.normalize_str(text))]

    def get_vocab(self) -> dict[str, int]:
        return dict(self.index)

    def convert_tokens_to_ids(self, token: str) -> int:
        return self.index[token]

    def _check(self, text: str) -> None:
        words = self.words(text)
        unknown = [w for w in words if w not in self.index]
        if unknown:
            known = ", ".join(w for w in self.vocabulary if w != PAD)
            more = f" and {len(unknown) - 10} more" if len(unknown) > 10 else ""
            raise ValueError(
                f"the bundled model does not know the word(s) {unknown[:10]}{more} in {shorten(text)}. "
                f"Its vocabulary is: {known}. Use DeepFloyd IF or Stable Diffusion for open vocabulary, "
                f"or learn a new concept token with textual inversion."
            )
        if len(words) > self.max_length:
            raise ValueError(
                f"{shorten(text)} has {len(words)} tokens; the bundled model reads at most {self.max_length}"
            )

    def encode(self, text: str) -> list[int]:
        """One caption -> ``max_length`` ids, padded with 0."""
        self._check(text)
        return self.hf_tokenizer(text, padding="max_length", max_length=self.max_length).input_ids

    def decode(self, ids: Sequence[int]) -> str:
        return self.hf_tokenizer.decode(list(ids), skip_special_tokens=True)

    def __call__(self, texts: Sequence[str]) -> torch.Tensor:
        """texts : list of B captions -> (B, max_length) long token ids."""
        if isinstance(texts, str):
            texts = [texts]
        if not texts:
            return torch.zeros(0, self.max_length, dtype=torch.long)
        for t in texts:
            self._check(t)
        return self.hf_tokenizer(list(texts), padding="max_length", max_length=self.max_length,
                                 return_tensors="pt").input_ids.long()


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
        """ids : (B,L) long token ids -> (B,L,D)."""
        return self.norm(self.transformer(self.embedding(ids) + self.position[None, : ids.shape[1]]))

    def forward(self, prompts: Sequence[str] | torch.Tensor) -> torch.Tensor:
        if isinstance(prompts, torch.Tensor):
            ids = prompts
        else:
            ids = self.tokenizer(prompts)
        return self.embed_ids(ids.to(self.embedding.weight.device))
