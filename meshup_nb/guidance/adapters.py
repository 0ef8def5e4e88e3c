"""LoRA adapters that act on chosen branches only.

A mesh concept is a LoRA adapter plus a rare token. If the adapter were on for the whole UNet call
it would also move the plain (unconditional) branch towards the target, and that pull does not
scale with the concept's weight: measured on the bundled model, deforming towards a LoRA concept
at weights 0.3 / 0.7 / 1.0 was not monotone, and only w = 1 with standard CFG reached the target.
So here the adapter acts per row of the batch: on its own target branch only. The blending branch
receives the concept through the blended activations, exactly as it receives a text concept
(attention.py blends after the output projection, so the adapter's share of every layer's output
enters at the concept's weight): at w = 0 the blending branch is the plain branch, at w = 1 the
target branch. The first version also ran the adapter at scale w on the blending branch, on top of
the blended activations, so the concept entered twice. Measured on the bundled model (icosphere
renders, t = 300 / 500 / 700): projecting eps_blend(w) - eps_plain on its value at w = 1 gave
0.81-0.87 at w = 0.7 that way, 0.73-0.80 now, and 0.71-0.72 for a text concept; at regulariser 3000
w = 0.7 and w = 1 then deformed the mesh equally far (bench concepts, 0.1535 / 0.1541).

How: the adapters stay *disabled* on the UNet (peft's layers return their base output) and a
forward hook on each peft LoRA layer adds ``scale[row] * scaling * B(A(x))`` - the vanilla LoRA
update of peft's ``Linear.forward`` - with one scale per row of the current call.
"""
from __future__ import annotations

from collections.abc import Iterator, Mapping
from contextlib import contextmanager

import torch
from torch import nn


class RowScaledAdapters:
    """Per-row LoRA scales for the UNet calls of one guidance step.

    names : adapter names attached to the UNet (see ``meshup_nb.lora.attach_adapter``); they must
    be disabled, as attach_adapter leaves them. Call :meth:`set_rows` before every UNet call.
    """

    def __init__(self, unet: nn.Module, names: set[str]):
        from peft.tuners.lora import LoraLayer

        self.names = sorted(names)
        self.layers = [m for m in unet.modules() if isinstance(m, LoraLayer) and any(n in m.lora_A for n in self.names)]
        attached = set().union(*(set(m.lora_A) for m in unet.modules() if isinstance(m, LoraLayer)))
        missing = [n for n in self.names if n not in attached]
        if missing:
            raise ValueError(f"adapters {missing} are not attached to this UNet; attach them with "
                             f"meshup_nb.lora.attach_adapter (attached: {sorted(attached)})")
        if any(not m.disable_adapters for m in self.layers):
            raise RuntimeError("the UNet's LoRA adapters are enabled (inside use_adapters?); branch adapters "
                               "need them disabled, or their update would count twice")
        for m in self.layers:
            variants = set(getattr(m, "lora_variant", {})) & set(self.names)
            if variants:
                raise ValueError(f"adapters {sorted(variants)} use a LoRA variant (DoRA, ...); only vanilla LoRA is supported")
        self._scales: dict[str, torch.Tensor] = {}

    def set_rows(self, scales: Mapping[str, torch.Tensor]) -> None:
        """scales : {adapter name: (rows,) float} for the next UNet call; absent names act nowhere."""
        self._scales = {n: s for n, s in scales.items() if bool((s != 0).any())}

    def _hook(self, module, args, output):
        x = args[0]
        for name, scale in self._scales.items():
            if name not in module.lora_A:
                continue
            lora_A, lora_B = module.lora_A[name], module.lora_B[name]
            update = lora_B(lora_A(module.lora_dropout[name](x.to(lora_A.weight.dtype)))) * module.scaling[name]
            row = scale.to(update.device, update.dtype).view(-1, *([1] * (update.ndim - 1)))
            output = output + (row * update).to(output.dtype)
        return output

    @contextmanager
    def installed(self) -> Iterator[RowScaledAdapters]:
        handles = [m.register_forward_hook(self._hook) for m in self.layers]
        try:
            yield self
        finally:
            for h in handles:
                h.remove()
            self._scales = {}
