"""Build a network whose weights a checkpoint replaces, without initialising those weights first.

At pi0.5's full size a random initialisation costs ~18 GB of float32 (before pi0.5's bf16 cast) and minutes of CPU
time, and loading a checkpoint into it holds a second copy of the weights beside the first. Parameters registered
inside ``parameters_on_meta()`` get a shape, a dtype and ``requires_grad`` but no storage, so their initialisation
costs nothing; buffers (rotary frequencies, position ids: values transformers computes in ``__init__`` and no
checkpoint holds) are built as usual. ``assign_weights`` then makes each checkpoint tensor the parameter it names,
cast to the dtype that parameter was built with. The result equals building, initialising and loading with
``load_state_dict`` (which copies into the built dtypes), while one copy of the weights is in memory.

Each tensor is read by ``StoredTensor`` into memory of its own: safetensors maps the file, so a tensor it returns is
the file's pages (a later write to the file would change the weights, and every page read stays resident until the
last tensor of the mapping is freed); a ``safe_open`` per tensor and a copy keep the weights apart from the file and
the resident set at the weights plus one tensor.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass

import torch
from safetensors import safe_open
from torch import Tensor, nn


@dataclass(frozen=True)
class StoredTensor:
    """One tensor of a safetensors file, read when called: ``stored(dtype)`` is a copy of it in ``dtype``."""

    path: str
    key: str
    shape: torch.Size
    device: str = "cpu"

    def __call__(self, dtype: torch.dtype | None = None) -> Tensor:
        with safe_open(self.path, framework="pt", device=self.device) as file:
            tensor = file.get_tensor(self.key)
            return tensor.to(dtype or tensor.dtype, copy=True)


def stored_tensors(path: str, device: str = "cpu") -> dict[str, StoredTensor]:
    """Every tensor of the safetensors file ``path`` by key, unread (the header only is read here)."""
    with safe_open(str(path), framework="pt") as file:
        shapes = {key: torch.Size(file.get_slice(key).get_shape()) for key in file.keys()}  # noqa: SIM118 (safe_open is not iterable)
    return {key: StoredTensor(str(path), key, shape, device) for key, shape in shapes.items()}


class ShapeMismatchError(RuntimeError):
    """A checkpoint tensor's shape is not the model's (raised before any tensor is read)."""


_ON_META: ContextVar[bool] = ContextVar("cfvla_parameters_on_meta", default=False)
_REGISTER_PARAMETER = nn.Module.register_parameter  # torch's own, before the wrapper below is installed


def _register_parameter(module: nn.Module, name: str, param: nn.Parameter | None) -> None:
    """``nn.Module.register_parameter``, which inside ``parameters_on_meta`` (in this thread) registers on meta."""
    if _ON_META.get() and param is not None and not param.is_meta:
        param = nn.Parameter(param.to("meta"), requires_grad=param.requires_grad)
    _REGISTER_PARAMETER(module, name, param)


@contextmanager
def parameters_on_meta() -> Iterator[None]:
    """Register every parameter created in the block on the meta device (buffers stay where they are built).

    The switch is per thread and per context (a ``ContextVar``): modules other threads build meanwhile are not
    affected, and blocks may nest. The wrapper stays installed; outside a block it is torch's own function.
    """
    if nn.Module.register_parameter is not _register_parameter:
        nn.Module.register_parameter = _register_parameter
    token = _ON_META.set(True)
    try:
        yield
    finally:
        _ON_META.reset(token)


def meta_tensors(module: nn.Module) -> list[str]:
    """Names of ``module``'s parameters and buffers that have no storage yet (on the meta device)."""
    return [name for name, tensor in module.state_dict(keep_vars=True).items() if tensor.is_meta]


def assign_weights(module: nn.Module, state: dict[str, Tensor | StoredTensor]) -> tuple[list[str], list[str]]:
    """Load ``state`` into ``module``, consuming it; return its (missing, unexpected) keys, as non-strict loading.

    A tensor on the meta device becomes a copy of the checkpoint's tensor in the tensor's built dtype, read one at a
    time, and parameters that share one tensor (tied weights) share it again afterwards; one saved key of such a
    group fills the others. Every other tensor is copied into, as ``load_state_dict`` does. Keys ``state`` lacks
    leave their tensors as they are: on the meta device when they were there (``meta_tensors`` names them).
    The assigned tensors bypass ``load_state_dict``'s hooks, so a module that needs them (the EMA's) is built with
    storage instead.
    """
    own = module.state_dict(keep_vars=True)
    missing = [key for key in own if key not in state]
    unexpected = [key for key in state if key not in own]
    mismatched = [
        f"{key}: checkpoint {tuple(state[key].shape)} vs model {tuple(own[key].shape)}"
        for key in state
        if key in own and tuple(state[key].shape) != tuple(own[key].shape)
    ]
    if mismatched:  # before any tensor is read
        raise ShapeMismatchError(f"{len(mismatched)} shape mismatches, e.g. {mismatched[:3]}")
    tied: dict[int, list[str]] = defaultdict(list)
    for key, tensor in own.items():
        if tensor.is_meta and isinstance(tensor, nn.Parameter):
            tied[id(tensor)].append(key)
    groups = [keys for keys in tied.values() if len(keys) > 1]
    for group in groups:  # the group's first key carries the tensor; the others are tied to it below
        saved = [key for key in group if key in state]
        if saved:
            state[group[0]] = state[saved[0]]
            for key in group[1:]:
                state.pop(key, None)
            missing = [key for key in missing if key not in group]
    for key in [key for key in state if key in own and own[key].is_meta]:
        built, value = own[key], state.pop(key)
        # an inference tensor exactly when the built one is, as load_state_dict's copy into it would be
        with torch.inference_mode(built.is_inference()):
            tensor = (
                value(built.dtype) if isinstance(value, StoredTensor) else value.to(built.dtype, copy=True)
            )
        owner, _, name = key.rpartition(".")
        holder = module.get_submodule(owner)
        if isinstance(built, nn.Parameter):
            holder._parameters[name] = nn.Parameter(tensor, requires_grad=built.requires_grad)
        else:
            holder._buffers[name] = tensor
    rest = {key: state.pop(key) for key in list(state) if key in own}
    module.load_state_dict(
        {k: v() if isinstance(v, StoredTensor) else v for k, v in rest.items()}, strict=False
    )
    for first, *others in groups:
        shared = module.get_parameter(first)
        for key in others:
            owner, _, name = key.rpartition(".")
            module.get_submodule(owner)._parameters[name] = shared
    return missing, unexpected
