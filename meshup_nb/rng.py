"""The random generators of one run, derived from its seed.

``primary`` is seeded with the run seed and draws what runs have always drawn from one generator,
in that order: each pass's cameras, then the guidance call's timestep and noise. Recorded runs
and checkpoints depend on that sequence, so it stays on one stream. Any other consumer takes a
stream of its own by name (``generators["name"]``), seeded from (seed, name): a consumer added
later, or a branch that draws only sometimes, then cannot shift the draws of any other.
"""
from __future__ import annotations

import hashlib

import torch

__all__ = ["RunGenerators", "stream_seed"]


def stream_seed(seed: int, name: str) -> int:
    """The seed of stream ``name`` of a run seeded with ``seed``: 63 bits of sha256("seed/name")."""
    digest = hashlib.sha256(f"{int(seed)}/{name}".encode()).digest()
    return int.from_bytes(digest[:8], "little") >> 1


class RunGenerators:
    """A run's CPU generators: ``primary`` and named streams created on first use.

    state_dict / load_state_dict give and take {"primary": state, "named": {name: state}}; a lone
    generator state (what checkpoints held before named streams) loads as the primary's."""

    def __init__(self, seed: int):
        self.seed = int(seed)
        self.primary = torch.Generator(device="cpu").manual_seed(self.seed)
        self._named: dict[str, torch.Generator] = {}

    def __getitem__(self, name: str) -> torch.Generator:
        if not isinstance(name, str) or not name or name == "primary":
            raise KeyError(f"a generator stream is named by a non-empty string other than 'primary', got {name!r}")
        if name not in self._named:
            self._named[name] = torch.Generator(device="cpu").manual_seed(stream_seed(self.seed, name))
        return self._named[name]

    def state_dict(self) -> dict:
        return {"primary": self.primary.get_state(), "named": {n: g.get_state() for n, g in self._named.items()}}

    def load_state_dict(self, state) -> None:
        """Put back ``state_dict()``'s result; streams it does not name had not drawn yet, so they
        start afresh from their seeds. The generator objects stay the same, so whoever holds one
        (a weight schedule) draws on from the state put back."""
        if isinstance(state, torch.Tensor):
            state = {"primary": state, "named": {}}
        self.primary.set_state(state["primary"])
        for name, generator in self._named.items():
            if name not in state["named"]:
                generator.manual_seed(stream_seed(self.seed, name))
        for name, named in state["named"].items():
            self[name].set_state(named)
