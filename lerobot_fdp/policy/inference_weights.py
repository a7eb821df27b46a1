"""The weights a policy loaded for inference samples with, where they are not its float32 parameters.

Two settings keep copies of some of the networks' layers and swap them in for one chunk's sampling
(``InferenceWeights.swapped``): int8 (``quantization.Int8Inference``, ``--policy.inference_quantization=int8``)
and reduced precision (``ReducedPrecisionWeights``, ``--policy.dtype=bfloat16``). The float32
parameters stay the policy's weights: ``state_dict``, ``save_pretrained``, training and the EMA never see
a copy. The copies are rebuilt when the float32 weights change (an optimizer step, ``load_state_dict``,
``.to()``, the EMA's swap through ``.data``), so they never go stale.

Reduced precision: under ``torch.autocast`` every Linear and convolution casts its float32 weight and bias
to bfloat16 at each call (autocast's cast cache keeps only trainable weights, and only within one
``autocast`` block: the frozen base is cast again at every layer and denoising step). At batch 1 a
denoising step is bound by reading the weights, and that cast reads the float32 weight and writes a
bfloat16 one before the matmul reads it again. ``ReducedPrecisionWeights`` holds those layers with their
weights already in the autocast dtype, so a step reads each weight once; autocast then casts only the
activations. The chunk is bit-identical to autocast over the float32 weights: the same round-to-nearest
cast, done once per weight change instead of once per call (``tests/test_precision.py``).
"""

from __future__ import annotations

import copy
from contextlib import contextmanager

import torch
from torch import nn

# The layers autocast runs in its lower precision whose weights it casts at every call.
REDUCED_PRECISION_LAYERS = (nn.Linear, nn.Conv1d, nn.Conv2d)


class InferenceWeights:
    """Copies of some of a model's layers, rebuilt when the model's weights change and swapped in
    while it samples. A subclass says which layers (``layers``), how each is copied (``copy``) and
    what must hold of the layers first (``check``)."""

    def __init__(self, swaps=None):
        """``swaps``: what swaps weights in through ``.data``, which the tensors' versions do not show,
        with its ``ema_active`` (the policy's ``TrainingLifecycle``)."""
        self._swaps = swaps
        self._fingerprint = None
        self._copies: dict[str, nn.Module] = {}

    def layers(self, model: nn.Module) -> dict[str, nn.Module]:
        """{qualified name: layer} of ``model``'s layers that get a copy."""
        raise NotImplementedError

    def copy(self, layer: nn.Module) -> nn.Module:
        """The copy of ``layer`` that sampling runs."""
        raise NotImplementedError

    def check(self, layers: dict[str, nn.Module]) -> None:
        """Raise where no copy can be built from these layers (nothing by default)."""

    def _state(self, layers: dict[str, nn.Module]) -> tuple:
        """What identifies the float32 weights: each tensor's storage and in-place version, and which of
        the EMA or the trained weights are in (diffusers' EMA swaps them through ``.data``)."""
        tensors = [t for layer in layers.values() for t in layer.parameters(recurse=False)]
        return getattr(self._swaps, "ema_active", None), tuple((t.data_ptr(), t._version) for t in tensors)

    def refresh(self, model: nn.Module) -> None:
        """Check the layers, and rebuild the copies if their weights changed since the last build."""
        layers = self.layers(model)
        self.check(layers)  # every chunk: a move to another device rebuilds nothing unchecked
        state = self._state(layers)
        if state != self._fingerprint:
            with torch.no_grad():
                self._copies = {name: self.copy(layer) for name, layer in layers.items()}
            self._fingerprint = state

    @property
    def modules(self) -> dict[str, nn.Module]:
        """{qualified name: copy} as last built."""
        return dict(self._copies)

    @contextmanager
    def swapped(self, model: nn.Module):
        """Within the block, ``model``'s layers are their copies (rebuilt first if the weights changed);
        restored on exit, also when sampling raises."""
        self.refresh(model)
        originals = []
        try:
            for name, twin in self._copies.items():
                parent_name, _, child = name.rpartition(".")
                parent = model.get_submodule(parent_name)
                originals.append((parent, child, parent._modules[child]))
                parent._modules[child] = twin
            yield
        finally:
            for parent, child, original in reversed(originals):
                parent._modules[child] = original


class ReducedPrecisionWeights(InferenceWeights):
    """Every Linear and convolution of a model with its weight and bias stored in ``dtype`` (bfloat16,
    or float16 on CUDA), for sampling under autocast in that dtype (``FDPModel.autocast``)."""

    def __init__(self, model: nn.Module, dtype: torch.dtype, swaps=None):
        super().__init__(swaps)
        self.dtype = dtype
        self.refresh(model)

    def layers(self, model: nn.Module) -> dict[str, nn.Module]:
        return {name: module for name, module in model.named_modules() if type(module) in REDUCED_PRECISION_LAYERS}

    def copy(self, layer: nn.Module) -> nn.Module:
        twin = copy.copy(layer)  # shares everything but its own parameter dict, filled below
        twin._parameters = {
            name: None if p is None else nn.Parameter(p.detach().to(self.dtype), requires_grad=False)
            for name, p in layer._parameters.items()
        }
        return twin
