"""The episodes of a file or folder: listing, reading one by one, reading all at once."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch
from tensordict import NestedKey, TensorDict
from tqdm import tqdm

from gradcem_torchrl.logging.errors import EpisodeFormatError
from gradcem_torchrl.logging.reader import EpisodeLog, Key, data_entries, read_episode_log
from gradcem_torchrl.logging.writer import PART_SUFFIX

__all__ = ["iter_episode_logs", "list_episode_files", "read_episodes"]


def list_episode_files(path: str | Path, *, include_partial: bool = False) -> list[Path]:
    """The episode files of a file or folder (searched recursively), in run/episode order.

    Args:
        path (str or Path): a file, or a folder of runs or of episodes.
        include_partial (bool): also list ``.mcap.part`` files (crashed or aborted episodes).

    Examples:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     list_episode_files(tmp)
        []
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file or folder")
    if path.is_file():
        return [path]
    patterns = ["*.mcap", f"*.mcap{PART_SUFFIX}"] if include_partial else ["*.mcap"]
    return sorted({p for pattern in patterns for p in path.rglob(pattern) if p.is_file()})


def iter_episode_logs(
    path: str | Path, *, include_partial: bool = False, progress: bool = False, **kwargs: Any
) -> Iterator[EpisodeLog]:
    """Reads the episodes of a file or folder one by one (see :func:`read_episode_log`).

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> from gradcem_torchrl.logging import EpisodeWriter, RunInfo
        >>> obs = torch.randn(3, 1)
        >>> steps = TensorDict({"obs": obs[:-1], "action": torch.randn(2, 1),
        ...     "next": {"obs": obs[1:], "reward": torch.randn(2, 1)}}, [2])
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     with EpisodeWriter(f"{tmp}/run/episode_000000.mcap", run=RunInfo("run")) as w:
        ...         w.write(steps)
        ...     [(log.path.name, log.steps) for log in iter_episode_logs(tmp)]
        [('episode_000000.mcap', 2)]
    """
    files = list_episode_files(path, include_partial=include_partial)
    for file in tqdm(files, desc="episodes", unit="file", disable=not progress):
        yield read_episode_log(file, **kwargs)


def read_episodes(
    path: str | Path,
    *,
    traj_key: NestedKey = ("collector", "traj_ids"),
    include_partial: bool = False,
    progress: bool = False,
    **kwargs: Any,
) -> TensorDict:
    """Every episode of a file or folder, concatenated, with episode numbers as trajectory ids.

    Args:
        path (str or Path): a file or folder.
        traj_key (NestedKey): where to store the episode number (0, 1, ... in file order).
        include_partial (bool): also read ``.mcap.part`` files.
        progress (bool): show a progress bar.

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> from gradcem_torchrl.logging import EpisodeWriter, RunInfo
        >>> obs = torch.randn(4, 1)
        >>> steps = TensorDict({"obs": obs[:-1], "action": torch.randn(3, 1),
        ...     "next": {"obs": obs[1:], "reward": torch.randn(3, 1)}}, [3])
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     for i in range(2):
        ...         with EpisodeWriter(f"{tmp}/e{i}.mcap", run=RunInfo("demo")) as w:
        ...             w.write(steps)
        ...     data = read_episodes(tmp)
        >>> data["collector", "traj_ids"].tolist()
        [0, 0, 0, 1, 1, 1]
    """
    parts, first, files = [], None, 0
    logs = iter_episode_logs(path, include_partial=include_partial, progress=progress, **kwargs)
    for index, log in enumerate(logs):
        files += 1
        if not log.steps:
            continue
        # Shapes per entry; dtypes may differ (concatenation promotes them, as torch.cat).
        shapes = {key: shape for key, (shape, _) in data_entries(log.data).items()}
        if first is None:
            first = (log.path, shapes)
        elif shapes != first[1]:
            raise EpisodeFormatError(log.path, _differs(shapes, *first))
        data = log.data
        data.set(traj_key, torch.full((log.steps,), index, dtype=torch.int64))
        parts.append(data)
    if not parts:
        found = f"{files} episode files, none with a complete step" if files else "no episode files"
        raise FileNotFoundError(f"{path}: {found}")
    return torch.cat(parts, 0)


def _differs(
    shapes: dict[Key, tuple[int, ...]], first_path: Path, first: dict[Key, tuple[int, ...]]
) -> str:
    """What an episode holds unlike the first one read, for :func:`read_episodes`' error."""
    only = [f"{k} only here" for k in sorted(set(shapes) - set(first))]
    only += [f"no {k}" for k in sorted(set(first) - set(shapes))]
    only += [
        f"{k} of shape {list(shapes[k])}, not {list(first[k])}"
        for k in sorted(set(shapes) & set(first))
        if shapes[k] != first[k]
    ]
    hint = (
        " convert_to_buffer keeps the entries every episode holds (a run's seed episodes "
        "have no planner diagnostics)."
        if set(shapes) != set(first)
        else ""
    )
    return (
        f"its entries differ from those of {first_path} ({'; '.join(only)}): one tensordict "
        f"cannot hold both.{hint}"
    )
