"""Predicted against real returns, per step of an episode: does the planner exploit the model?

At each real step the planner predicts the return of its H-step plan under the model
(``("planner", "return")``, written by :class:`~gradcem_torchrl.world_model.PlaNetPolicy`
and kept in the rollout and in the MCAP episode logs). The real counterpart is the sum of
the next H real rewards, earned while the plan is re-planned at every step. A planner
that exploits model error raises the first while the second stays or falls.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from tensordict import NestedKey, TensorDictBase

__all__ = ["PredictionReport", "prediction_report"]


@dataclass(frozen=True)
class PredictionReport:
    """Per-step predicted and real H-step returns of one or more episodes."""

    horizon: int
    """H: the planned steps each prediction covers."""
    predicted: list[float]
    """The model's return of the plan made at each step with H real steps left after it."""
    realized: list[float]
    """The sum of the H real rewards from that step on."""

    @property
    def gap(self) -> float:
        """Mean of predicted − realized: positive when the planner is over-optimistic."""
        if not self.predicted:
            return float("nan")
        return sum(p - r for p, r in zip(self.predicted, self.realized, strict=True)) / len(
            self.predicted
        )

    def summary(self) -> dict[str, float | int]:
        """Means of both series, their gap and the number of steps."""
        count = len(self.predicted)
        return {
            "horizon": self.horizon,
            "steps": count,
            "predicted_mean": sum(self.predicted) / count if count else float("nan"),
            "realized_mean": sum(self.realized) / count if count else float("nan"),
            "gap_mean": self.gap,
        }

    def to_dict(self) -> dict:
        return {**asdict(self), "summary": self.summary()}

    @classmethod
    def merge(cls, reports: list[PredictionReport]) -> PredictionReport:
        """The steps of several episodes' reports (same horizon) as one report."""
        if not reports:
            raise ValueError("No prediction reports to merge.")
        horizons = {report.horizon for report in reports}
        if len(horizons) != 1:
            raise ValueError(f"Cannot merge reports of different horizons {sorted(horizons)}.")
        return cls(
            horizons.pop(),
            [value for report in reports for value in report.predicted],
            [value for report in reports for value in report.realized],
        )


def prediction_report(
    episode: TensorDictBase,
    horizon: int,
    *,
    predicted_key: NestedKey = ("planner", "return"),
    reward_key: NestedKey = ("next", "reward"),
) -> PredictionReport:
    """Predicted and real H-step returns of one episode ``[T]`` (a rollout or a read-back log).

    Steps closer than H to the episode's end have fewer than H real rewards after them and
    are left out.

    Raises:
        KeyError: when the episode holds no predicted returns (a planner without
            diagnostics, or a log recorded without them), naming the key.
        ValueError: for a horizon below 1 or an episode that is not one-dimensional.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> steps = TensorDict({"planner": {"return": torch.full((5,), 3.0)},
        ...                     "next": {"reward": torch.ones(5, 1)}}, [5])
        >>> report = prediction_report(steps, horizon=2)
        >>> report.predicted, report.realized, report.gap
        ([3.0, 3.0, 3.0, 3.0], [2.0, 2.0, 2.0, 2.0], 1.0)
    """
    if horizon < 1:
        raise ValueError(f"horizon must be at least 1, got {horizon}.")
    if episode.batch_dims != 1:
        raise ValueError(
            f"Expected one episode of batch [T], got batch size {tuple(episode.batch_size)}."
        )
    predicted = episode.get(predicted_key, None)
    if predicted is None:
        raise KeyError(
            f"The episode has no predicted returns at {predicted_key!r}: record it with a "
            "planner that writes diagnostics (PlaNetPolicy's diagnostics_key)."
        )
    reward = episode.get(reward_key).reshape(episode.shape[0], -1).sum(-1).double()
    windows = reward.unfold(0, horizon, 1).sum(-1) if reward.numel() >= horizon else reward[:0]
    count = windows.numel()
    return PredictionReport(
        horizon,
        predicted.reshape(-1)[:count].double().tolist(),
        windows.tolist(),
    )
