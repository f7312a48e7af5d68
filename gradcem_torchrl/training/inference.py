"""Loading a trained agent from a checkpoint, for evaluation and planning."""

from __future__ import annotations

import dataclasses
import warnings
from pathlib import Path
from typing import Any

from torchrl.checkpoint import Checkpoint, CheckpointError, CheckpointRotation

from gradcem_torchrl.planners import PlannerConfig
from gradcem_torchrl.training.agent import Agent, AgentSpec, build_agent
from gradcem_torchrl.training.checkpointing import (
    AGENT_COMPONENT,
    CHECKSUMS,
    verify_checksums,
    write_checksums,
)
from gradcem_torchrl.training.checksums import has_checksums, newest_complete
from gradcem_torchrl.training.config import TrainConfig, config_from_dict
from gradcem_torchrl.training.layout import RunFolder
from gradcem_torchrl.training.rotation import refuse_unreadable_newer

__all__ = ["export_checkpoint", "find_checkpoint", "load_agent", "load_config"]


def find_checkpoint(path: str | Path) -> Path:
    """A checkpoint from a run folder, a ``checkpoints`` folder or a checkpoint itself.

    In a folder, the newest checkpoint with its checksums: a newer one without them is being
    written (a live run) or was interrupted, and is passed over with a warning naming it. A
    folder whose checkpoints all predate checksums gives its newest. A newer checkpoint
    folder whose manifest is damaged is a :class:`CheckpointCorruptError`, not skipped.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"No such checkpoint or run folder: {path}")
    if Checkpoint.is_checkpoint(path):
        return path
    for folder in (RunFolder(path).checkpoints, path):
        if folder.is_dir():
            rotation = CheckpointRotation(folder, keep_last=1_000_000)
            found = rotation.checkpoints()
            refuse_unreadable_newer(rotation, found[-1] if found else None, "evaluate")
            if found:
                return newest_complete(found, stacklevel=2)
    raise ValueError(f"{path} is neither a checkpoint nor a folder holding checkpoints.")


def load_config(path: str | Path) -> TrainConfig:
    """The training configuration stored in a checkpoint (see :func:`find_checkpoint`).

    Raises:
        ValueError: a configuration this version cannot read (an unknown field, written by
            a newer version), naming the checkpoint; or none it can read (missing or damaged:
            a :class:`CheckpointCorruptError` naming the file, where the checksums do).
    """
    checkpoint = find_checkpoint(path)
    saved: dict[str, Any] = {}
    try:
        Checkpoint(config=saved).load(checkpoint, components=["config"])
    except CheckpointError as error:  # damaged: the checksums say which file, when it has them
        if checkpoint.is_dir() and has_checksums(checkpoint):
            verify_checksums(checkpoint)
        raise ValueError(
            f"The checkpoint {checkpoint} holds no readable configuration ({error})."
        ) from None
    if not saved:  # a value that is no mapping (null, a list) leaves it empty: no defaults
        raise ValueError(
            f"The checkpoint {checkpoint} holds no readable configuration (not a mapping of "
            "its sections)."
        )
    try:
        return config_from_dict(saved)
    except (TypeError, ValueError) as error:
        raise ValueError(
            f"The checkpoint {checkpoint} holds a configuration this version cannot read "
            f"({error}): load it with the version that wrote it."
        ) from None


def load_agent(
    path: str | Path,
    *,
    planner: PlannerConfig | None = None,
    device: str | None = None,
    config: TrainConfig | None = None,
) -> tuple[TrainConfig, Agent]:
    """The configuration and trained world model of a checkpoint, with a planner.

    Args:
        path: a run folder, its ``checkpoints`` folder, or one checkpoint.
        planner: plan with this instead of the run's planner (e.g. another budget).
        device: where to load the model (default: the run's, else CUDA when available).
        config: the checkpoint's configuration when the caller has read it already
            (:func:`load_config`), so that it is not read twice.
    """
    source = find_checkpoint(path)
    if not has_checksums(source):
        warnings.warn(
            f"{source} has no {CHECKSUMS}: loading it unverified (it predates checksums, or "
            "its save was interrupted)",
            UserWarning,
            stacklevel=2,
        )
    elif source.is_dir():
        verify_checksums(source)
    config = load_config(source) if config is None else config
    overrides: dict[str, Any] = {"device": device} if device is not None else {}
    if planner is not None:
        overrides["planner"] = planner
    config = dataclasses.replace(config, **overrides)
    agent = build_agent(config, spec=read_agent_spec(source), exploration_noise=0.0)
    Checkpoint(model=agent.model).load(
        source, components=["model"], map_location=agent.model.device
    )
    agent.model.eval()
    return config, agent


def read_agent_spec(checkpoint: Path) -> AgentSpec | None:
    """The :class:`AgentSpec` a checkpoint stored, or ``None`` for one written before they
    were (then :func:`build_agent` reads it off a probe environment)."""
    if AGENT_COMPONENT not in Checkpoint.manifest(checkpoint)["components"]:
        return None
    saved: dict[str, Any] = {}
    Checkpoint(**{AGENT_COMPONENT: saved}).load(checkpoint, components=[AGENT_COMPONENT])
    return AgentSpec.from_dict(saved)


def export_checkpoint(source: str | Path, out: str | Path, *, device: str = "cpu") -> Path:
    """Writes the world model, config and counters of a run's checkpoint to ``out``.

    No optimiser, replay buffer or RNG: a small checkpoint to ship and evaluate
    (:func:`load_agent` reads it); resuming training needs the full one. The model is
    loaded on ``device`` to be written (a run trained on a GPU exports on a CPU machine);
    the configuration keeps the run's own ``device``.

    Raises:
        FileExistsError: ``out`` exists (a checkpoint save would replace it, whatever it holds).
    """
    if Path(out).exists():
        raise FileExistsError(f"{out} exists: export to a new path (nothing was written).")
    source = find_checkpoint(source)
    config = load_config(source)
    _, agent = load_agent(source, device=device, config=config)
    state: dict[str, Any] = {}
    Checkpoint(state=state).load(source, components=["state"])
    components = dict(model=agent.model, config=config.to_dict(), state=state)
    saved = Checkpoint(**components, **{AGENT_COMPONENT: agent.spec.to_dict()}).save(out)
    write_checksums(saved)
    return saved
