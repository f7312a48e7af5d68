"""Predicted against real H-step returns: computed by hand, logged to MCAP and read back."""

from __future__ import annotations

import json

import pytest
import torch
from tensordict import TensorDict

from gradcem_torchrl.logging import EpisodeWriter, RunInfo, read_episode
from gradcem_torchrl.training.prediction import PredictionReport, prediction_report


def episode(rewards: list[float], predicted: list[float]) -> TensorDict:
    steps = len(rewards)
    return TensorDict(
        {
            "observation": torch.zeros(steps, 2),
            "action": torch.zeros(steps, 1),
            "planner": {
                "return": torch.tensor(predicted),
                "action_sequence": torch.zeros(steps, 3, 1),
            },
            "next": {
                "observation": torch.zeros(steps, 2),
                "reward": torch.tensor(rewards).unsqueeze(-1),
                "done": torch.zeros(steps, 1, dtype=torch.bool),
            },
        },
        batch_size=[steps],
    )


def test_report_by_hand():
    steps = episode([1.0, 2.0, 3.0, 4.0, 5.0], [10.0, 9.0, 8.0, 7.0, 6.0])
    report = prediction_report(steps, horizon=3)
    # Windows with 3 real rewards left: 1+2+3, 2+3+4, 3+4+5.
    assert report.realized == [6.0, 9.0, 12.0]
    assert report.predicted == [10.0, 9.0, 8.0]
    assert report.gap == pytest.approx((4 + 0 - 4) / 3)
    summary = report.summary()
    assert summary == {
        "horizon": 3,
        "steps": 3,
        "predicted_mean": 9.0,
        "realized_mean": 9.0,
        "gap_mean": pytest.approx(0.0),
    }


def test_an_episode_shorter_than_the_horizon_has_no_steps():
    report = prediction_report(episode([1.0, 2.0], [5.0, 5.0]), horizon=3)
    assert report.predicted == [] and report.realized == []
    assert report.summary()["steps"] == 0


def test_merge_pools_the_steps_and_refuses_mixed_horizons():
    a = prediction_report(episode([1.0, 1.0, 1.0], [3.0, 3.0, 3.0]), horizon=2)
    b = prediction_report(episode([0.0, 2.0, 2.0], [1.0, 1.0, 1.0]), horizon=2)
    merged = PredictionReport.merge([a, b])
    assert merged.predicted == [3.0, 3.0, 1.0, 1.0]
    assert merged.realized == [2.0, 2.0, 2.0, 4.0]
    assert merged.gap == pytest.approx((1 + 1 - 1 - 3) / 4)
    with pytest.raises(ValueError, match="different horizons"):
        PredictionReport.merge([a, prediction_report(episode([1.0] * 3, [1.0] * 3), horizon=1)])


def test_missing_predictions_and_bad_inputs_are_named():
    steps = episode([1.0, 2.0], [1.0, 1.0]).exclude("planner")
    with pytest.raises(KeyError, match="no predicted returns"):
        prediction_report(steps, horizon=1)
    with pytest.raises(ValueError, match="horizon must be at least 1"):
        prediction_report(episode([1.0], [1.0]), horizon=0)
    with pytest.raises(ValueError, match="one episode"):
        prediction_report(episode([1.0, 2.0], [1.0, 1.0]).unsqueeze(0), horizon=1)


def test_the_report_of_a_logged_episode_read_back_equals_the_live_one(tmp_path):
    gen = torch.Generator().manual_seed(0)
    live = episode(torch.randn(20, generator=gen).tolist(), torch.randn(20, generator=gen).tolist())
    path = tmp_path / "episode.mcap"
    with EpisodeWriter(path, run=RunInfo("prediction")) as writer:
        writer.write(live)
    logged = read_episode(path)
    expected = prediction_report(live, horizon=4)
    assert prediction_report(logged, horizon=4) == expected
    # The evaluate command writes the same report as JSON; it reads back unchanged.
    document = json.loads(json.dumps(expected.to_dict()))
    restored = PredictionReport(document["horizon"], document["predicted"], document["realized"])
    assert restored == expected and document["summary"]["steps"] == 17
