"""Importing one part of the package loads only that part."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

HEAVY = ("torch", "torchrl", "matplotlib", "dm_control", "gymnasium")


def loaded_after(statement: str) -> list[str]:
    code = f"import sys, json; {statement}; print(json.dumps(sorted(sys.modules)))"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return json.loads(done.stdout.splitlines()[-1])


@pytest.mark.parametrize(
    "module",
    [
        "gradcem_torchrl",
        "gradcem_torchrl.logging.errors",
        "gradcem_torchrl.world_model.config",
        "gradcem_torchrl.training.checksums",
    ],
)
def test_light_imports_load_nothing_heavy(module):
    modules = loaded_after(f"import {module}")
    assert [name for name in HEAVY if name in modules] == []


def test_a_training_submodule_loads_no_collector_world_model_or_logs():
    modules = loaded_after("import gradcem_torchrl.training.layout")
    mine = [name for name in modules if name.startswith("gradcem_torchrl.")]
    assert [name for name in mine if name.startswith("gradcem_torchrl.world_model.")] == []
    assert "gradcem_torchrl.training.run" not in modules and "mcap" not in modules


def test_training_without_recording_needs_no_mcap(tmp_path):
    # [control] without [logs]: mcap is missing; --no-record must train, recording must say so.
    block = "import sys; sys.modules['mcap'] = None; from pipelines import train"
    argv = ["--preset", "debug", "--no-tensorboard", "--run-dir"]
    quiet = f"{block}; train.main({[*argv, str(tmp_path / 'quiet'), '--no-record']!r})"
    done = subprocess.run([sys.executable, "-c", quiet], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "done: 4 episodes" in done.stdout and not (tmp_path / "quiet" / "episodes").exists()
    recording = f"{block}; train.main({[*argv, str(tmp_path / 'logged')]!r})"
    done = subprocess.run([sys.executable, "-c", recording], capture_output=True, text=True)
    assert done.returncode != 0 and "pip install 'gradcem-torchrl[logs]'" in done.stderr
    assert "--no-record" in done.stderr and not (tmp_path / "logged").exists()


def test_training_without_tensorboard_is_refused_before_anything_is_made(tmp_path):
    # [control] without [tensorboard]: the presets log to TensorBoard; the refusal names the
    # extra and the flag that trains without it, and leaves no folder.
    block = "import sys; sys.modules['tensorboard'] = None; from pipelines import train"
    argv = ["--preset", "debug", "--no-record", "--run-dir", str(tmp_path / "run")]
    done = subprocess.run(
        [sys.executable, "-c", f"{block}; train.main({argv!r})"], capture_output=True, text=True
    )
    assert done.returncode != 0 and "gradcem-torchrl[tensorboard]" in done.stderr
    assert "--no-tensorboard" in done.stderr and not (tmp_path / "run").exists()


def test_replay_summary_needs_no_plotting_packages(tmp_path):
    # [logs] without [plots]: summary, convert and recover load neither matplotlib nor PIL.
    block = "import sys; sys.modules['matplotlib'] = sys.modules['PIL'] = None"
    done = subprocess.run(
        [
            sys.executable,
            "-c",
            f"{block}; from pipelines import replay; replay.main(['summary', {str(tmp_path)!r}])",
        ],
        capture_output=True,
        text=True,
    )
    assert "matplotlib" not in done.stderr and "PIL" not in done.stderr, done.stderr[-2000:]
    assert "no episode files" in done.stdout + done.stderr


@pytest.mark.parametrize(
    "statement",
    [
        "import gradcem_torchrl.planners",
        "from gradcem_torchrl import GradCEMPlanner, PointMassEnv, planner_settings",
        "from gradcem_torchrl.world_model import PlaNetWorldModel, LatentImaginationEnv",
    ],
)
def test_the_planners_need_no_optional_extra(statement):
    # What `pip install gradcem-torchrl` (no extras) must be able to run.
    modules = loaded_after(statement)
    assert "torchrl" in modules
    extras = ("matplotlib", "dm_control", "gymnasium", "mcap", "tensorboard", "pygame")
    assert [name for name in extras if name in modules] == []


def test_root_names_resolve_lazily_and_unknown_names_are_named():
    import gradcem_torchrl
    from gradcem_torchrl.planners import GradCEMPlanner

    assert gradcem_torchrl.GradCEMPlanner is GradCEMPlanner
    assert "GradCEMPlanner" in dir(gradcem_torchrl) and gradcem_torchrl.__version__ == "0.1.0"
    with pytest.raises(AttributeError, match="no attribute 'Planner'"):
        _ = gradcem_torchrl.Planner
