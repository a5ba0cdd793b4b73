"""oneDNN with packed weights for pi0.5's float32 vision tower on a CPU (``pi05_packed_vision``).

pi0.5 keeps SigLIP and its projector in float32 even in bf16 mode, and at full size on a CPU that tower is a large
part of a chunk (~2 s of cf's 5.2 s with one camera, bf16, 2 cores). PyTorch runs a float32 ``nn.Linear`` on a CPU
through MKL's sgemm, which on the AMD EPYC this project measures on reached 70-89 GFLOP/s on one core; oneDNN's
matmul with the weight reordered once into its blocked layout (``torch.ops.mkldnn._reorder_linear_weight``, the op
Inductor's frozen graphs use) reached 165-183, and SigLIP-So400m at 224 px took 1508 against 3055 ms on one thread
(``benchmarks/linear_kernels.py``). Both are float32 throughout: only the order of the sums differs
(max difference 4.5e-6 on outputs of magnitude ~4), like any change of BLAS.

``PackedLinear`` is an ``nn.Linear`` (same parameters, same state-dict keys) that takes this path when nothing needs
autograd: float32 weights and input on a CPU, no autocast, and no gradient to record (grad mode off, or neither the
input nor the parameters require one, as in a frozen tower). Otherwise it is ``nn.Linear``. The packed copy is made
at its first use and kept (about the float weights' size again: ~1.7 GB for SigLIP-So400m and the projector); it is
remade when the weight changes: its storage or version counter (an optimizer step, ``load_state_dict``, ``.to()``, an
EMA swap), or the entries compared on every call (a dense write through ``.data``, which bypasses the version
counter: one entry per output row and ``PROBE_ENTRIES`` more; after a sparse edit through ``.data``, call
``forget_packed``). It is dropped on any ``_apply``, ``load_state_dict``, ``forget_packed(model)``, and when a call
does not take the path (a training pass, a cast to bf16); not on ``train()`` / ``eval()``, which change no weight
(LeRobot's ``PI05Policy.predict_action_chunk`` calls ``eval()`` on every chunk).

Exact in float32. In ``pi05_dtype=bfloat16`` the tower's float32 features are rounded to bf16 for Gemma, so a change
in their last float32 bits moves some of those roundings and the actions with them: on a CPU in bf16 the output is not
LeRobot's bit for bit (measured at full size: README, ``pi05_packed_vision``).
"""

from __future__ import annotations

import logging

import torch
from torch import Tensor, nn

from .pi05_fast_paths import ForgetsOnChange, weights_key

logger = logging.getLogger(__name__)

PROBE_ENTRIES = 64  # weight entries compared on every call to see writes that bypass the version counter
_AVAILABLE: bool | None = None  # whether this PyTorch can pack and run a oneDNN linear (probed once)


def packing_available() -> bool:
    """Whether this PyTorch build runs oneDNN's packed float32 linear on this CPU (probed once, on a tiny layer)."""
    global _AVAILABLE
    if _AVAILABLE is None:
        try:
            weight, x = torch.ones(4, 8), torch.ones(2, 8)
            packed = torch.ops.mkldnn._reorder_linear_weight(weight, None)
            out = torch.ops.mkldnn._linear_pointwise(x, packed, None, "none", [], "")
            _AVAILABLE = bool(torch.equal(out, x @ weight.T))
        except (AttributeError, RuntimeError, NotImplementedError) as error:
            logger.info(
                "pi05_packed_vision: oneDNN's packed linear is unavailable here (%s); using nn.Linear", error
            )
            _AVAILABLE = False
    return _AVAILABLE


class PackedLinear(ForgetsOnChange, nn.Linear):
    """``nn.Linear`` whose float32 CPU forward without autograd runs oneDNN with a packed copy of its weight.

    ``packing`` (default on) switches the path; off, the layer is ``nn.Linear`` exactly.
    """

    def forward(self, x: Tensor) -> Tensor:
        if self._packs(x):
            packed = self._packed_weight()
            if packed is not None:
                bias = None if self.bias is None else self.bias.detach()
                return torch.ops.mkldnn._linear_pointwise(x, packed, bias, "none", [], "")
        elif "_packed" in self.__dict__ and self.__dict__.get("packing", True):
            self.forget()  # e.g. a training pass, or cast to bf16: the copy would only hold memory
        return super().forward(x)

    def _packed_weight(self) -> Tensor | None:
        """Return the packed copy of the current weight (made now if it changed); None without a version counter."""
        weight = self.weight.detach()  # shares the weight's storage and version counter
        key = weights_key(weight)
        if key is None:  # made under torch.inference_mode(): never keep a copy
            return None
        # Entries compared on every call, so that a dense write through .data (which bypasses the version counter,
        # as PEFT's merge does) is seen: the first column (one entry per output row) and PROBE_ENTRIES spread over
        # the rest. A sparse edit through .data can miss them: call forget_packed(model) after one.
        probe = torch.cat([weight[:, 0], weight.reshape(-1)[:: max(1, weight.numel() // PROBE_ENTRIES)]])
        # one tuple, replaced whole: another thread never sees half of one
        kept = self.__dict__.get("_packed")
        if kept is None or kept[0] != key or not torch.equal(kept[1], probe):
            self.forget()
            # The source stays referenced while its copy is in use, so its address cannot be reused by a new
            # weight that would then look unchanged.
            kept = (key, probe.clone(), weight, torch.ops.mkldnn._reorder_linear_weight(weight, None))
            self.__dict__["_packed"] = kept
        return kept[3]

    def __getstate__(self) -> dict:
        """Pickle and deepcopy without the packed copy (an MKLDNN tensor has no storage to copy); it is remade."""
        state = super().__getstate__()
        state.pop("_packed", None)
        return state

    def _packs(self, x: Tensor) -> bool:
        if not self.__dict__.get("packing", True) or torch.compiler.is_compiling():
            return False
        if x.device.type != "cpu" or x.dtype != torch.float32 or self.weight.dtype != torch.float32:
            return False
        if x.dim() < 2 or torch.is_autocast_enabled("cpu"):
            return False
        if torch.is_grad_enabled() and (x.requires_grad or any(p.requires_grad for p in self.parameters())):
            return False
        return packing_available()

    def forget(self) -> None:
        """Drop the packed copy of the weight."""
        self.__dict__.pop("_packed", None)


def install_packed_linears(parts: list[nn.Module]) -> list[PackedLinear]:
    """Turn every plain ``nn.Linear`` under ``parts`` into a ``PackedLinear`` (same parameter objects); return them."""
    installed = []
    for part in parts:
        for module in part.modules():
            if type(module) is nn.Linear:
                module.__class__ = PackedLinear
            if isinstance(module, PackedLinear):
                installed.append(module)
    return installed


def set_packing(layers: list[PackedLinear], on: bool) -> None:
    """Switch the packed path of ``layers`` on or off (their packed copies are kept for when it is on again)."""
    for layer in layers:
        layer.__dict__["packing"] = on


def forget_packed(model: nn.Module) -> None:
    """Drop every packed weight copy under ``model``."""
    for module in model.modules():
        if isinstance(module, PackedLinear):
            module.forget()
