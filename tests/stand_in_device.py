"""A stand-in accelerator for placement tests on a CPU-only machine: PyTorch's ``meta`` device.

Meta tensors have shapes and dtypes but no values, and an op that mixes them with CPU
tensors fails exactly as one mixing CUDA and CPU tensors does ("Tensor on device meta is
not on the expected device cpu!"; 0-dim CPU scalars may mix, as with CUDA). What meta
cannot do is hand values back: under :class:`MetaAccelerator` a value read off a meta
tensor (``item``, ``bool``, ``float``, ``tolist``) and a copy off it (``.to("cpu")``,
``.cpu()``, ``copy_``) see zeros instead of failing, or, for a tensor only moved there
and back, the values it was moved with. So a whole pipeline runs on it, every device
crossing it makes must be explicit, and the numbers it computes mean nothing: the tests
assert placement, shapes and files, never values.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch
import torch.fx.experimental._config
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torch.overrides import TorchFunctionMode
from torchrl.collectors import Collector

META = torch.device("meta")

_READS = frozenset(
    {
        torch.Tensor.item,
        torch.Tensor.__bool__,
        torch.Tensor.__float__,
        torch.Tensor.__int__,
        torch.Tensor.__index__,
        torch.Tensor.tolist,
        torch.Tensor.numpy,
    }
)


def _on_meta(value: object) -> bool:
    return isinstance(value, torch.Tensor) and value.device.type == "meta"


def _off_meta(value: object) -> object:
    """What a copy of a meta tensor to the CPU gives: the values it was moved over with, or
    zeros for one computed there; anything else as it is."""
    if not _on_meta(value):
        return value
    moved = getattr(value, _MOVED_FROM, None)
    if moved is not None and moved.shape == value.shape:
        return moved.to(value.dtype)
    return torch.zeros(value.shape, dtype=value.dtype)


_MOVED_FROM = "_stand_in_moved_from"
"""The attribute that keeps, on a meta tensor moved over from the CPU, the tensor it was."""


class _ZerosOffMeta(TorchFunctionMode):
    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in _READS and args and _on_meta(args[0]):
            return func(_off_meta(args[0]), *args[1:], **kwargs)
        try:
            out = func(*args, **kwargs)
        except NotImplementedError as error:  # a copy off the device: what CUDA would copy
            if "Cannot copy out of meta tensor" not in str(error):
                raise
            return func(*(_off_meta(a) for a in args), **kwargs)
        if func is torch.Tensor.to and _on_meta(out) and not _on_meta(args[0]):
            setattr(out, _MOVED_FROM, args[0].detach())  # a round trip keeps the values
        return out


class _ParameterlessView(TensorDictModuleBase):
    """The policy, with its parameters out of the collector's sight (see below)."""

    def __init__(self, policy: TensorDictModuleBase) -> None:
        super().__init__()
        object.__setattr__(self, "_policy", policy)  # not a submodule: no parameters seen
        self.in_keys, self.out_keys = list(policy.in_keys), list(policy.out_keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._policy(tensordict)


@contextlib.contextmanager
def MetaAccelerator() -> Iterator[torch.device]:
    """Runs the block with ``meta`` standing in for an accelerator; yields the device.

    Two things in TorchRL's collector tell meta from CUDA, and are bridged here: it only
    knows how to synchronise CPU, CUDA, MPS and NPU devices (for meta, as for the CPU, there
    is nothing to wait for), and it takes a policy with meta parameters for one whose
    weights are still to come, and then never writes its outputs (so the policy is handed
    to it without its parameters in sight; the devices are the ones passed to it).
    """
    original_sync, original_init = Collector._get_sync_fn, Collector.__init__

    def sync_fn(self, device):
        if device is not None and device.type == "meta":
            return lambda: None
        return original_sync(self, device)

    def init(self, create_env_fn, policy=None, *args, **kwargs):
        if isinstance(policy, nn.Module) and any(_on_meta(p) for p in policy.parameters()):
            policy = _ParameterlessView(policy)
            kwargs.setdefault("trust_policy", True)  # its devices are the ones passed
        original_init(self, create_env_fn, policy, *args, **kwargs)

    Collector._get_sync_fn, Collector.__init__ = sync_fn, init
    nonzero = torch.fx.experimental._config.meta_nonzero_assume_all_nonzero
    torch.fx.experimental._config.meta_nonzero_assume_all_nonzero = True  # samplers on meta
    try:
        with _ZerosOffMeta():
            yield META
    finally:
        Collector._get_sync_fn, Collector.__init__ = original_sync, original_init
        torch.fx.experimental._config.meta_nonzero_assume_all_nonzero = nonzero
