"""The training loop. It receives its collaborators instead of building them."""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import NestedKey, TensorDictBase, unravel_key
from torch import nn, optim
from torchrl.data import ReplayBuffer
from torchrl.record.loggers import Logger

from gradcem_torchrl.precision import update_autocast
from gradcem_torchrl.training.checkpointing import RunCheckpointer, TrainState
from gradcem_torchrl.training.trajectories import (
    DONE_KEY,
    TRAJ_KEY,
    WORKER_KEY,
    renumber_trajectories,
    worker_episode_counts,
)

__all__ = ["LoopSettings", "Trainer"]

Evaluator = Callable[[], dict[str, float]]


@dataclass(frozen=True)
class LoopSettings:
    """When the loop updates, logs, evaluates and checkpoints."""

    updates_per_batch: int
    """Gradient updates after each collected batch, once the seed episodes are in."""
    seed_episodes: int
    """Episodes collected before the first update."""
    episodes_per_batch: int
    """Episodes in one collected batch."""
    sequences: int
    """Sequences per training batch (the sampler returns them flat)."""
    grad_clip: float
    """Gradient-norm clip."""
    log_every_updates: int = 25
    """Loss logging period."""
    eval_every_episodes: int = 0
    """Evaluation period (0: never)."""
    checkpoint_every_episodes: int = 0
    """Checkpoint period (0: only at the end)."""
    update_dtype: torch.dtype = torch.float32
    """What the loss's forward pass computes in: another dtype than float32 runs it under
    ``torch.autocast`` (mixed precision; parameters and gradients stay float32)."""
    step_by: Literal["frames", "updates"] = "frames"
    """The counter scalars are logged at: env ``frames`` online, ``updates`` offline (where
    no frames are collected)."""


class Trainer:
    """PlaNet's loop: collect a batch of episodes, store it, update the model, repeat.

    A checkpoint is written right after a batch is stored and before its updates (which
    it records as pending), so a resumed run makes exactly the updates the killed run
    was about to make, with the same samples.

    Args:
        collector (Iterable[TensorDictBase]): yields batches of whole episodes.
        buffer (ReplayBuffer): the trajectory buffer; ``sample()`` gives flat slices, on any
            device (they are moved to the model's).
        model (nn.Module): what the checkpoints save (the world model); its parameters'
            device is where the updates run.
        loss (nn.Module): TensorDict in, TensorDict of losses (with ``"loss"``) out.
        optimizer (optim.Optimizer): over the loss's parameters.
        loggers (list[Logger]): scalar sinks.
        checkpointer (RunCheckpointer, optional): where checkpoints go.
        evaluator (callable, optional): runs evaluation episodes, returns metrics.
        settings (LoopSettings): the schedule.
        state (TrainState): the counters (restored ones when resuming).
        store_keys (list[NestedKey]): the keys of a batch that go into the buffer; with the
            trajectory ids and ``("next", "done")``, which the renumbering reads.
        on_batch (callable, optional): called with each batch and the state (progress bars).
        sync_weights (callable, optional): sends the model's weights to the collection
            workers; called after every round of updates (e.g. the collector's
            ``update_policy_weights_``).
        collect_metrics (callable, optional): extra metrics logged with each batch, from
            the batch (flattened to one dimension; e.g. the policy's planning latency, which
            the steps carry from whichever process collected them).

    Episodes are recorded by the environment as its steps are made
    (:class:`~gradcem_torchrl.logging.RecordSteps`), not by the loop.

    Examples:
        Any collaborators will do: here three 4-step episodes from a list, and a linear
        model learning the reward from the observation.

        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torch import nn
        >>> from torchrl.data import LazyTensorStorage, SliceSampler, TensorDictReplayBuffer
        >>> _ = torch.manual_seed(0)
        >>> traj = ("collector", "traj_ids")
        >>> def episode():
        ...     obs, done = torch.randn(4, 2), torch.tensor([[False]] * 3 + [[True]])
        ...     nxt = {"obs": obs, "reward": obs.sum(-1, keepdim=True), "done": done}
        ...     return TensorDict({"action": torch.randn(4, 1), "next": nxt,
        ...                        traj: torch.zeros(4, dtype=torch.int64)}, [4])
        >>> class RewardLoss(nn.Module):
        ...     def __init__(self, model):
        ...         super().__init__()
        ...         self.model = model
        ...     def forward(self, batch):  # [B, T]
        ...         error = self.model(batch["next", "obs"]) - batch["next", "reward"]
        ...         return TensorDict({"loss": error.pow(2).mean()})
        >>> model = nn.Linear(2, 1)
        >>> sampler = SliceSampler(slice_len=4, traj_key=traj, strict_length=True)
        >>> trainer = Trainer(
        ...     collector=[episode() for _ in range(3)],
        ...     buffer=TensorDictReplayBuffer(storage=LazyTensorStorage(100), sampler=sampler,
        ...                                   batch_size=8),
        ...     model=model,
        ...     loss=RewardLoss(model),
        ...     optimizer=torch.optim.Adam(model.parameters(), lr=0.1),
        ...     loggers=[],
        ...     settings=LoopSettings(updates_per_batch=20, seed_episodes=1,
        ...                           episodes_per_batch=1, sequences=2, grad_clip=10.0),
        ...     state=TrainState(),
        ...     store_keys=["action", ("next", "obs"), ("next", "reward"), ("next", "done"), traj],
        ... )
        >>> state = trainer.run()
        >>> state.episodes, state.updates, len(trainer.buffer)
        (3, 60, 12)
        >>> trainer.history[-1]["loss"] < trainer.history[0]["loss"] / 10
        True
    """

    def __init__(
        self,
        *,
        collector: Iterable[TensorDictBase],
        buffer: ReplayBuffer,
        model: nn.Module,
        loss: nn.Module,
        optimizer: optim.Optimizer,
        loggers: list[Logger],
        settings: LoopSettings,
        state: TrainState,
        store_keys: list[NestedKey],
        checkpointer: RunCheckpointer | None = None,
        evaluator: Evaluator | None = None,
        on_batch: Callable[[TensorDictBase, TrainState], None] | None = None,
        collect_metrics: Callable[[TensorDictBase], dict[str, float]] | None = None,
        sync_weights: Callable[[], None] | None = None,
    ) -> None:
        self.collector = collector
        self.buffer = buffer
        self.model = model
        self.loss = loss
        self.optimizer = optimizer
        self.loggers = loggers
        self.settings = settings
        self.state = state
        self.store_keys = store_keys
        self.checkpointer = checkpointer
        self.evaluator = evaluator
        self.on_batch = on_batch
        self.collect_metrics = collect_metrics
        self.sync_weights = sync_weights
        self.device = next(model.parameters()).device
        """Where samples go before the loss (a memory-mapped buffer's are on the CPU)."""
        self.history: list[dict[str, float]] = []
        """Every update's losses, in order (what the resume test compares)."""

    def log(self, metrics: dict[str, float], step: int | None = None) -> None:
        step = getattr(self.state, self.settings.step_by) if step is None else step
        for logger in self.loggers:
            for name, value in metrics.items():
                logger.log_scalar(name, value, step=step)

    def update(self, count: int) -> None:
        """``count`` gradient steps on freshly sampled sequences."""
        self.loss.train()
        for _ in range(count):
            batch = self.buffer.sample().reshape(self.settings.sequences, -1)  # [B, T]
            batch = batch.to(self.device)
            with self._autocast():
                losses = self.loss(batch)
            self.optimizer.zero_grad(set_to_none=True)
            losses["loss"].backward()
            params = [p for group in self.optimizer.param_groups for p in group["params"]]
            grad_norm = nn.utils.clip_grad_norm_(params, self.settings.grad_clip)
            names = [*losses.keys(), "grad_norm"]
            read = torch.stack([*losses.values(), grad_norm]).detach().tolist()  # one sync
            values = dict(zip(names, read, strict=True))
            if not all(math.isfinite(value) for value in read):
                raise FloatingPointError(
                    f"Update {self.state.updates + 1} was not taken: its loss or gradient is "
                    f"not finite ({', '.join(f'{k}={v:.4g}' for k, v in values.items())}); "
                    "the weights are those after the last finite update. Check the replay "
                    "data (non-finite rewards or observations) and the learning rate."
                )
            self.optimizer.step()
            self.history.append(values)
            self.state.updates += 1
            self.state.pending_updates = max(self.state.pending_updates - 1, 0)
            if self.state.updates % self.settings.log_every_updates == 0:
                self.log({f"train/{k}": v for k, v in values.items()})
        if count > 0 and self.sync_weights is not None:
            self.sync_weights()

    def _autocast(self) -> contextlib.AbstractContextManager:
        return update_autocast(self.device, self.settings.update_dtype)

    def store(self, batch: TensorDictBase, seconds: float) -> None:
        """Adds a collected batch to the buffer and logs its episodes."""
        stored_keys = {unravel_key(key) for key in self.store_keys}
        needed = [key for key in (TRAJ_KEY, DONE_KEY) if unravel_key(key) not in stored_keys]
        if needed:
            raise ValueError(
                f"store_keys must include {needed}: the loop renumbers the trajectories it "
                "stores by their ids and done flags, and the sampler cuts slices at them."
            )
        flat = batch.reshape(-1)
        present = set(flat.keys(include_nested=True, leaves_only=True))
        missing = [key for key in self.store_keys if key not in present]
        if missing:
            raise KeyError(
                f"The collected batch lacks {missing}: the environment does not give what "
                "the world model trains on (pixels vs state observations?)."
            )
        _refuse_early_termination(flat)
        _refuse_non_finite(flat.select(*self.store_keys))
        if ("next", WORKER_KEY) in batch.keys(include_nested=True):
            for worker, count in worker_episode_counts(batch).items():
                key = str(worker)
                self.state.worker_episodes[key] = self.state.worker_episodes.get(key, 0) + count
        stored = batch.select(*self.store_keys)  # a new TensorDict: the ids change in it only
        self.state.trajectories = renumber_trajectories(stored, self.state.trajectories)
        self.buffer.extend(stored.reshape(-1))
        self.state.frames += flat.numel()
        self.state.episodes += self.settings.episodes_per_batch
        reward = flat.get(("next", "reward")).sum().item() / self.settings.episodes_per_batch
        metrics = {
            "collect/episode_return": reward,
            "collect/fps": flat.numel() / max(seconds, 1e-9),
            "collect/episodes": float(self.state.episodes),
        }
        if self.collect_metrics is not None:  # NaN: nothing measured (no planned step)
            metrics.update({k: v for k, v in self.collect_metrics(flat).items() if v == v})
        self.log(metrics)

    def run(self) -> TrainState:
        """Finishes the updates and evaluation owed by a checkpoint, then collects and trains
        to the end."""
        self.update(self.state.pending_updates)
        self._evaluate_if_pending()
        started = time.perf_counter()
        for batch in self.collector:
            self.store(batch, time.perf_counter() - started)
            if self.state.episodes >= self.settings.seed_episodes:
                self.state.pending_updates = self.settings.updates_per_batch
            self.state.pending_eval = self.evaluator is not None and self._due(
                self.settings.eval_every_episodes
            )
            self._maybe_checkpoint()
            self.update(self.state.pending_updates)
            self._evaluate_if_pending()
            if self.on_batch is not None:
                self.on_batch(batch, self.state)
            started = time.perf_counter()
        if self.checkpointer is not None:
            self._save()
        return self.state

    def _due(self, every: int) -> bool:
        return every > 0 and self.state.episodes % every < self.settings.episodes_per_batch

    def _maybe_checkpoint(self) -> None:
        if self.checkpointer is not None and self._due(self.settings.checkpoint_every_episodes):
            self._save()

    def _save(self) -> None:
        self.checkpointer.save(self.state, self.model, self.optimizer, self.buffer)

    def _evaluate_if_pending(self) -> None:
        if self.evaluator is None or not self.state.pending_eval:
            return
        with torch.no_grad():
            metrics = self.evaluator()
        self.log({f"eval/{k}": v for k, v in metrics.items()})
        self.state.evaluations += 1
        self.state.pending_eval = False


def _refuse_early_termination(batch: TensorDictBase) -> None:
    """Raises a ``ValueError`` for a batch in which an episode terminated, before it is
    stored: the schedule, the episode logs' numbering and the returns count fixed-length
    episodes (PlaNet's tasks end by time limit only, a truncation)."""
    terminated = batch.get(("next", "terminated"), None)
    if terminated is not None and bool(terminated.any()):
        raise ValueError(
            f"The environment terminated {int(terminated.sum())} episode(s) in this batch "
            "before the step limit: training counts fixed-length episodes (PlaNet's tasks end "
            "by time limit only), so tasks that end early are not supported for training; "
            "evaluate runs on them. Gymnasium's Hopper, Walker2d, Ant and Humanoid run "
            "fixed-length episodes with terminate_when_unhealthy=False (EnvConfig."
            "gymnasium_kwargs; --gymnasium-kwarg terminate_when_unhealthy=false)."
        )


def _refuse_non_finite(batch: TensorDictBase) -> None:
    """Raises :class:`FloatingPointError` naming the float entries of a collected batch that
    hold NaN or infinite values (a diverging planner or env), before they are stored."""
    bad = [
        key
        for key, value in batch.items(include_nested=True, leaves_only=True)
        if value.is_floating_point() and bool(value.isfinite().logical_not_().any())
    ]
    if bad:
        raise FloatingPointError(
            f"The collected batch holds NaN or infinite values in {bad}; it is not stored "
            "(the planner's actions or the environment diverged)."
        )
