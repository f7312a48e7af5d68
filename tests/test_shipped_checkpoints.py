"""The shipped models load and play their tasks: the study's (`checkpoints/paper-state/TASK`) and
the pixel model (`checkpoints/cartpole-swingup-pixels`)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from gradcem_torchrl.study.grid import GRIDS
from gradcem_torchrl.training.inference import load_agent
from pipelines import evaluate

STUDY = Path(__file__).parents[1] / "checkpoints" / "paper-state"
TASKS = sorted(path.name for path in STUDY.iterdir() if path.is_dir())


def test_the_study_ships_models_of_the_first_tasks_in_order():
    # Tasks finish in the order: what is shipped is a prefix of the grid's tasks.
    order = GRIDS["paper-state"].tasks
    assert len(TASKS) >= 2 and tuple(TASKS) == tuple(sorted(order[: len(TASKS)]))


@pytest.mark.parametrize("task", TASKS)
def test_a_shipped_study_model_evaluates_on_its_task(task, tmp_path):
    config, _ = load_agent(STUDY / task)
    assert config.env.task == task and not config.env.from_pixels
    out = tmp_path / "eval.json"
    evaluate.main(
        [
            *(str(STUDY / task), "--planner", "cem", "--episodes", "1", "--optim-steps", "1"),
            *("--num-candidates", "20", "--top-k", "4", "--json", str(out)),
        ]
    )
    result = json.loads(out.read_text())
    assert len(result["returns"]) == 1 and result["checkpoint"].endswith(task)


PIXELS = Path(__file__).parents[1] / "checkpoints" / "cartpole-swingup-pixels"


def test_the_shipped_pixel_model_plans_from_camera_frames(tmp_path):
    config, agent = load_agent(PIXELS)
    assert config.env.task == "cartpole-swingup" and config.env.from_pixels
    assert agent.model.config.observation == "pixels"
    out = tmp_path / "eval.json"
    evaluate.main(
        [
            *(str(PIXELS), "--planner", "cem", "--episodes", "1", "--optim-steps", "1"),
            *("--num-candidates", "20", "--top-k", "4", "--json", str(out)),
        ]
    )
    result = json.loads(out.read_text())
    assert len(result["returns"]) == 1 and result["checkpoint"].endswith(PIXELS.name)


def test_evaluate_prints_each_episode_as_it_ends(tmp_path, capsys):
    out = tmp_path / "eval.json"
    evaluate.main(
        [
            *(str(STUDY / TASKS[0]), "--planner", "cem", "--episodes", "2", "--optim-steps", "1"),
            *("--num-candidates", "8", "--top-k", "2", "--json", str(out)),
        ]
    )
    returns = json.loads(out.read_text())["returns"]
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("episode")]
    assert [line.split(":")[0] for line in lines] == ["episode 1/2", "episode 2/2"]
    assert [float(line.split("return ")[1].split()[0]) for line in lines] == pytest.approx(
        returns, abs=0.05
    )
