"""Replay-storage checkpoints that hold the steps written, not the storage's whole capacity."""

from __future__ import annotations

import json
from pathlib import Path

from tensordict import TensorDict
from torchrl.data import TensorStorage
from torchrl.data.replay_buffers.checkpointers import TensorStorageCheckpointer

__all__ = ["WrittenStepsCheckpointer"]


class WrittenStepsCheckpointer(TensorStorageCheckpointer):
    """TorchRL's checkpointer of TensorDict storages, saving only the steps written.

    TorchRL's :class:`~torchrl.data.replay_buffers.checkpointers.TensorStorageCheckpointer`
    saves the whole capacity, written or not: a pixel run's checkpoint at 17 500 of its
    100 000 64×64 frames holds 1.2 GB, 1 GB of it never written (and whatever memory the
    storage was allocated with, so two runs' checkpoints differ there), and PlaNet's
    million-step buffer would take 12 GB a checkpoint from the first one on. This one saves
    the rows ``[0, len(storage))`` (all of them once the storage is full and wraps round),
    in the same files and metadata, and loads checkpoints written by either: a
    full-capacity one is copied whole.

    A replay buffer's ``checkpointer`` (one-dimensional storages of TensorDicts), or a
    storage's.

    Examples:
        >>> import tempfile
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage
        >>> storage = LazyTensorStorage(1000)
        >>> storage.checkpointer = WrittenStepsCheckpointer()
        >>> storage.set(torch.arange(3), TensorDict({"x": torch.ones(3, 2)}, [3]))
        >>> folder = tempfile.mkdtemp()
        >>> storage.dumps(folder)
        >>> TensorDict.load_memmap(folder).shape
        torch.Size([3])
        >>> loaded = LazyTensorStorage(1000)
        >>> loaded.checkpointer = WrittenStepsCheckpointer()
        >>> loaded.loads(folder)
        >>> len(loaded), loaded.get(torch.arange(3))["x"].sum().item()
        (3, 6.0)
    """

    def dumps(self, storage: TensorStorage, path: str | Path) -> None:
        path = Path(path)
        _refuse_scratch_dir(storage, path)
        path.mkdir(exist_ok=True)
        written = len(storage)
        if written:
            _check_one_dimensional(storage)
            storage._storage[:written].memmap(path, copy_existing=True)
        self._write_metadata(path, {}, is_pytree=False, length=written)

    def loads(self, storage: TensorStorage, path: str | Path) -> None:
        path = Path(path)
        _refuse_scratch_dir(storage, path)
        metadata = json.loads((path / "storage_metadata.json").read_text())
        written = metadata["len"]
        if not written:
            storage._len = 0
            return
        if metadata["is_pytree"]:
            raise ValueError(
                f"{path} holds a pytree storage; {type(self).__name__} loads TensorDict "
                "storages only."
            )
        saved = TensorDict.load_memmap(path, allow_pickle=True)
        if saved.shape[0] > storage.max_size:
            raise ValueError(
                f"{path} holds {saved.shape[0]} steps, more than this storage's capacity "
                f"({storage.max_size}): load it into a buffer of the run's capacity."
            )
        if not storage.initialized:
            storage._init(saved[0])
        _check_one_dimensional(storage)
        storage._storage[: saved.shape[0]].update_(saved)
        storage._len = written


def _refuse_scratch_dir(storage: TensorStorage, path: Path) -> None:
    """Refuses a checkpoint folder that is the memory-mapped storage's own (TorchRL's
    checkpointer maps such a folder in place; this one writes and reads a copy)."""
    scratch = getattr(storage, "scratch_dir", None)
    if scratch is not None and Path(scratch).resolve() == path.resolve():
        raise ValueError(
            f"{path} is the storage's own scratch_dir: WrittenStepsCheckpointer saves a copy "
            "of the steps written, into another folder (or use TorchRL's "
            "TensorStorageCheckpointer, which maps that folder in place)."
        )


def _check_one_dimensional(storage: TensorStorage) -> None:
    if storage.ndim != 1:
        raise ValueError(
            f"WrittenStepsCheckpointer saves one-dimensional storages; this one has "
            f"ndim={storage.ndim}."
        )
