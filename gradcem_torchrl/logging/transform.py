"""Recording where the steps are made: an environment transform that logs every step.

Appended last to a real environment, :class:`RecordSteps` hands each step to a
:class:`~gradcem_torchrl.logging.CollectorRecorder` as it happens, instead of each finished
collector batch. A crash then loses at most the steps since the last flush of the episode
in progress (``RecorderConfig.flush_every``), not the whole episode.
"""

from __future__ import annotations

from tensordict import TensorDictBase
from torchrl.envs.transforms import Transform

from gradcem_torchrl.logging.recorder import CollectorRecorder

__all__ = ["RecordSteps"]


class RecordSteps(Transform):
    """Writes every ``env.step`` to episode files through ``recorder``.

    Each environment row (batch entry) is one trajectory: its episode file opens at its
    first step and closes at its ``done`` step, or when the row is reset before it (e.g. a
    second ``env.rollout(n)`` that stopped short of ``done``: the episode is closed without
    ``done``); the next episode of that row gets the next file. The step's action and the
    policy's outputs (planner diagnostics) are taken from the input tensordict, the
    observations from both sides of the step.

    Args:
        recorder (CollectorRecorder): where the steps go; its owner closes it (episodes
            still open are then closed without ``done``, or aborted as ``.part``).
        owns_recorder (bool): the transform is the owner: closing the env closes the
            recorder (a collector worker's env, closed when the collector shuts down; a
            worker that dies leaves its open episode a ``.part`` of the flushed steps).
            Defaults to ``False``.

    Examples:
        >>> import tempfile
        >>> from tensordict import TensorDict
        >>> from torchrl.envs import TransformedEnv
        >>> from gradcem_torchrl.envs import PointMassEnv
        >>> from gradcem_torchrl.logging import RecorderConfig, RunInfo, read_episode
        >>> env = PointMassEnv.single_obstacle(dims=2, horizon=5)
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     config = RecorderConfig(folder=tmp, observation_keys=("position",))
        ...     with CollectorRecorder(config, RunInfo("run")) as recorder:
        ...         recorded = TransformedEnv(env, RecordSteps(recorder))
        ...         _ = recorded.rollout(5, break_when_any_done=False)
        ...     [path.name for path in recorder.closed], read_episode(recorder.closed[0]).shape
        (['episode_000000.mcap'], torch.Size([5]))
    """

    def __init__(self, recorder: CollectorRecorder, *, owns_recorder: bool = False) -> None:
        super().__init__()
        self.recorder = recorder
        self.owns_recorder = owns_recorder

    def close(self) -> None:
        if self.owns_recorder:
            self.recorder.close()

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_dims == 0:  # one environment: the fast path, nothing merged
            self.recorder.record_step(tensordict, next_tensordict)
        else:
            step = tensordict.exclude("next")
            step.set("next", next_tensordict)
            self.recorder.record(step.unsqueeze(-1))  # [*batch, 1]: one step per row
        return next_tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        """Ends the open episodes of the rows being reset: every row of an environment of
        batch ``[]`` or reset without a ``"_reset"`` mask, else the rows the mask selects."""
        mask = None if tensordict is None else tensordict.get("_reset", None)
        if tensordict_reset.batch_dims == 0 or mask is None:
            self.recorder.end_rows()
        else:
            rows = tensordict_reset.batch_size.numel()
            chosen = mask.reshape(rows, -1).any(-1)
            if chosen.any():
                self.recorder.end_rows(chosen.nonzero().flatten().tolist())
        return tensordict_reset
