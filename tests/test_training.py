"""The training pipeline on the debug preset: collect, train, evaluate, checkpoint, resume."""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
import warnings

import pytest
import torch
from killing import Killed, run_until_killed_after_checkpoint
from tensordict import TensorDict
from torchrl.checkpoint import Checkpoint

from gradcem_torchrl.envs import EnvConfig
from gradcem_torchrl.training import (
    PRESETS,
    CheckpointMismatchError,
    RunCheckpointer,
    TrainState,
    build_agent,
    config_from_dict,
    train,
)
from gradcem_torchrl.training.builders import TRAJ_KEY, build_replay_buffer
from gradcem_torchrl.training.checkpointing import CheckpointCorruptError
from gradcem_torchrl.training.config import ReplayConfig
from pipelines import train as train_cli

DEBUG = PRESETS["debug"]


def test_debug_preset_end_to_end(tmp_path):
    run = tmp_path / "run"
    train_cli.main(["--preset", "debug", "--run-dir", str(run)])
    state = json.loads((run / "state.json").read_text())
    assert state == {
        "episodes": 4,
        "frames": 80,
        "updates": 9,
        "pending_updates": 0,
        "evaluations": 2,
        "pending_eval": False,
        "trajectories": 4,
        "worker_episodes": {},
        "log_sizes": {},
    }
    assert config_from_dict(json.loads((run / "config.json").read_text())) == DEBUG
    scalars = run / "logs" / "scalars"
    losses = (scalars / "train" / "loss.csv").read_text().splitlines()
    assert len(losses) == 9
    assert all(torch.isfinite(torch.tensor(float(line.split(",")[1]))) for line in losses)
    assert len((scalars / "eval" / "return_mean.csv").read_text().splitlines()) == 2
    assert (scalars / "eval" / "planning_ms.csv").exists()
    # Planned steps only: the 2 seed episodes (frames 20, 40) act at random and have none.
    planned = (scalars / "collect" / "planning_ms.csv").read_text().splitlines()
    assert [line.split(",")[0] for line in planned] == ["60", "80"]
    checkpoints = sorted(p.name for p in (run / "checkpoints").iterdir())
    assert checkpoints == ["checkpoint-000000000060", "checkpoint-000000000080"]  # keep_last=2
    logged = sorted(p.name for p in (run / "episodes" / "run").iterdir())
    assert logged == [f"episode_{i:06d}.mcap" for i in range(4)] + [
        "eval_000000.mcap",
        "eval_000001.mcap",
    ]
    assert list((run / "tensorboard").glob("events.out.tfevents.*"))
    _check_debug_run_contents(run)


def _values(path) -> list[float]:
    return [float(line.split(",")[1]) for line in path.read_text().splitlines()]


def _check_debug_run_contents(run) -> None:
    """What the debug run's files say agrees with itself: returns, losses, plans, actions."""
    from gradcem_torchrl.logging import read_episode

    scalars, logged = run / "logs" / "scalars", run / "episodes" / "run"
    episodes = [read_episode(logged / f"episode_{i:06d}.mcap") for i in range(4)]
    evals = [read_episode(logged / f"eval_{i:06d}.mcap") for i in range(2)]
    # Each logged return is the sum of the rewards of the episode logged for it.
    sums = [float(e["next", "reward"].sum()) for e in episodes]
    assert _values(scalars / "collect" / "episode_return.csv") == pytest.approx(sums, rel=1e-6)
    eval_sums = [float(e["next", "reward"].sum()) for e in evals]
    assert _values(scalars / "eval" / "return_mean.csv") == pytest.approx(eval_sums, rel=1e-6)
    # The logged loss is PlaNet's: weighted KL (at least the free nats) + reconstruction + reward.
    model = DEBUG.model
    kl, reco, reward, total = (
        _values(scalars / "train" / f"{name}.csv")
        for name in ("loss_kl", "loss_reconstruction", "loss_reward", "loss")
    )
    assert min(kl) >= model.free_nats
    expected = [
        model.kl_weight * k + r + model.reward_weight * w
        for k, r, w in zip(kl, reco, reward, strict=True)
    ]
    assert total == pytest.approx(expected, rel=1e-5)
    # Seed episodes act at random, the others plan; evaluation acts on the plan's first
    # action, collection adds exploration noise to it; every action stays in [-1, 1].
    seed = DEBUG.collect.seed_episodes
    assert all(("planner", "action_sequence") not in e.keys(True) for e in episodes[:seed])
    horizon = DEBUG.planner.planning_horizon
    for episode in episodes[seed:] + evals:
        assert episode["planner", "action_sequence"].shape == (20, horizon, 1)
    for episode in evals:
        torch.testing.assert_close(episode["action"], episode["planner", "action_sequence"][:, 0])
    for episode in episodes[seed:]:
        assert not torch.allclose(episode["action"], episode["planner", "action_sequence"][:, 0])
    assert all(bool((e["action"].abs() <= 1).all()) for e in episodes + evals)


def kill_after_checkpoint(monkeypatch, run, *, episodes: int) -> None:
    """Trains ``DEBUG`` in ``run`` and dies right after the checkpoint at ``episodes``."""
    run_until_killed_after_checkpoint(monkeypatch, lambda: train(DEBUG, run), episodes=episodes)


@pytest.mark.parametrize("killed_at", [1, 3], ids=["seed_episodes", "planned_episodes"])
def test_a_resumed_run_is_the_uninterrupted_run(tmp_path, monkeypatch, killed_at):
    from gradcem_torchrl.logging import read_episode

    reference = train(DEBUG, tmp_path / "uninterrupted")
    kill_after_checkpoint(monkeypatch, tmp_path / "killed", episodes=killed_at)
    resumed = train(DEBUG, tmp_path / "killed", resume=True)
    assert resumed.state.episodes == 4 and resumed.state.updates == 9
    # After episode 3's checkpoint: its 3 owed updates (4-6), then episode 4 and updates
    # 7-9; after episode 1's (a seed episode, no updates), episodes 2-4 and all 9 updates.
    # The same losses, so the same samples of the same collected steps.
    done = 3 * max(killed_at - DEBUG.collect.seed_episodes, 0)
    assert resumed.history == reference.history[done:]
    # The same episodes (the envs go on through their seeds' episodes) and evaluations
    # (the second one's env starts its second episode, as the run's own did).
    logs = [tmp_path / name / "episodes" / name for name in ("uninterrupted", "killed")]
    for name in ("episode_000003.mcap", "eval_000001.mcap"):
        first, again = (read_episode(folder / name) for folder in logs)
        torch.testing.assert_close(again, first, rtol=0, atol=0)
    first, again = (
        tmp_path / name / "logs" / "scalars" / "eval" / "return_mean.csv"
        for name in ("uninterrupted", "killed")
    )
    assert _values(again) == _values(first)


def test_two_runs_of_one_seed_save_the_same_generator_states(tmp_path):
    # Whatever the process drew before, a run seeds torch, NumPy and Python alike, so the
    # RNG states its checkpoints save are the seed's (not the process's history).
    import random

    import numpy as np

    saved = []
    for name, draws in (("first", 1), ("second", 7)):
        np.random.rand(draws), random.random(), torch.rand(draws)
        train(DEBUG, tmp_path / name)
        latest = sorted((tmp_path / name / "checkpoints").glob("checkpoint-*"))[-1]
        sums = json.loads((latest / "checksums.json").read_text())
        saved.append({k: v for k, v in sums.items() if "-rng/" in k})
    assert len(saved[0]) >= 3  # the generators' states: Python's (json), torch's, NumPy's
    assert saved[1] == saved[0]


def test_checkpoint_round_trip_restores_parameters(tmp_path, monkeypatch):
    agent = build_agent(DEBUG)
    optimizer = torch.optim.Adam(agent.model.parameters())
    buffer = build_replay_buffer(DEBUG.replay, tmp_path / "buffer")
    buffer.extend(_fake_episodes(2, 10))
    checkpointer = RunCheckpointer(tmp_path / "ckpt", DEBUG.to_dict())
    from gradcem_torchrl.training import TrainState

    checkpointer.save(TrainState(episodes=2, frames=20), agent.model, optimizer, buffer)
    other = build_agent(dataclasses.replace(DEBUG, seed=1))
    torch.manual_seed(123)
    for p in other.model.parameters():
        torch.nn.init.normal_(p)
    other_buffer = build_replay_buffer(DEBUG.replay, tmp_path / "buffer2")
    state = checkpointer.load_latest(
        other.model, torch.optim.Adam(other.model.parameters()), other_buffer
    )
    assert state.frames == 20 and len(other_buffer) == 20
    for a, b in zip(
        agent.model.state_dict().values(), other.model.state_dict().values(), strict=True
    ):
        assert torch.equal(a, b)
    # The components keep the names every checkpoint was written with (older ones load).
    saved = checkpointer.latest()
    names = set(Checkpoint.manifest(saved)["components"])
    assert names == {"model", "optimizer", "rng", "state", "config", "buffer"}
    # Written on a GPU (the tensors say cuda:0), loaded on this CPU: onto the model's device.
    _as_if_written_on_cuda(saved)
    third = build_agent(DEBUG)
    optimizer = torch.optim.Adam(third.model.parameters())
    checkpointer.load_latest(third.model, optimizer, None)
    for a, b in zip(agent.model.parameters(), third.model.parameters(), strict=True):
        assert torch.equal(a, b) and b.device == torch.device("cpu")
    # Without the buffer when asked: a buffer passed to save is left out.
    lean = RunCheckpointer(tmp_path / "lean", DEBUG.to_dict(), include_buffer=False)
    path = lean.save(TrainState(), agent.model, torch.optim.Adam(agent.model.parameters()), buffer)
    assert "buffer" not in Checkpoint.manifest(path)["components"]
    # keep_last defaults to 2.
    rotation = RunCheckpointer(tmp_path / "rotation", DEBUG.to_dict())
    for frames in (1, 2, 3):
        rotation.save(TrainState(frames=frames), agent.model, optimizer, None)
    assert sorted(p.name for p in (tmp_path / "rotation").iterdir()) == [
        "checkpoint-000000000002",
        "checkpoint-000000000003",
    ]
    _rng_state_of_a_gpu_run_loads_on_a_cpu_machine(monkeypatch)


def _rng_state_of_a_gpu_run_loads_on_a_cpu_machine(monkeypatch) -> None:
    """A GPU run's RNG state holds the CUDA generators': without CUDA, TorchRL's own state
    refuses it; ours restores the others and says which it left."""
    from torchrl.checkpoint import GlobalRNGState

    from gradcem_torchrl.training.checkpointing import PortableRNGState

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    torch.manual_seed(7)
    cpu_only = GlobalRNGState().state_dict()
    saved = {**cpu_only, "torch_cuda": [torch.zeros(16, dtype=torch.uint8)]}
    expected = torch.rand(3)
    with pytest.raises(RuntimeError, match="CUDA is unavailable"):
        GlobalRNGState().load_state_dict(saved)
    with pytest.warns(UserWarning) as warned:
        PortableRNGState().load_state_dict(saved)
    assert torch.equal(torch.rand(3), expected)
    (warning,) = warned
    assert str(warning.message) == (
        "The checkpoint holds CUDA random-generator state but this machine has no CUDA "
        "device: the CPU, NumPy and Python generators are restored, the CUDA ones are not "
        "(they are not used here)."
    )
    # The caller's line, not the library's (under mutation testing, mutmut's trampoline is
    # one more frame between the two, so the test only asks which file it is not).
    assert not warning.filename.endswith("checkpointing.py")
    torch.manual_seed(8)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # nothing to leave out: no warning
        PortableRNGState().load_state_dict(cpu_only)
    assert torch.equal(torch.rand(3), expected)


def test_rng_state_of_a_run_on_more_gpus_loads_the_states_of_the_devices_here(monkeypatch):
    # torch.cuda.set_rng_state_all would index a second device this machine lacks.
    from torchrl.checkpoint import GlobalRNGState

    from gradcem_torchrl.training.checkpointing import PortableRNGState

    restored = []
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    monkeypatch.setattr(torch.cuda, "set_rng_state_all", restored.extend)
    states = [torch.full((16,), i, dtype=torch.uint8) for i in range(2)]
    saved = {**GlobalRNGState().state_dict(), "torch_cuda": states}
    with pytest.warns(UserWarning, match="states of 2 CUDA devices, this machine has 1"):
        PortableRNGState().load_state_dict(saved)
    assert len(restored) == 1 and torch.equal(restored[0], states[0])
    restored.clear()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # as many as here: all, without a warning
        PortableRNGState().load_state_dict({**saved, "torch_cuda": states[:1]})
    assert len(restored) == 1


def _as_if_written_on_cuda(checkpoint) -> None:
    """Marks every saved tensor of ``checkpoint`` as saved from ``cuda:0`` (what a GPU run
    writes) and rewrites its checksums: loading it here needs the map to the CPU."""
    from gradcem_torchrl.training.checkpointing import write_checksums

    for schema in checkpoint.glob("components/*/state.json"):
        text = schema.read_text()
        schema.write_text(text.replace('"device":"cpu"', '"device":"cuda:0"'))
    write_checksums(checkpoint)


def test_checkpoint_of_another_config_is_refused_and_changes_nothing(tmp_path):
    agent = build_agent(DEBUG)
    optimizer = torch.optim.Adam(agent.model.parameters())
    RunCheckpointer(tmp_path, DEBUG.to_dict()).save(TrainState(), agent.model, optimizer, None)
    bigger = dataclasses.replace(DEBUG, model=dataclasses.replace(DEBUG.model, belief_size=32))
    target = build_agent(bigger)
    before = [p.clone() for p in target.model.parameters()]
    with pytest.raises(CheckpointMismatchError, match="differs in: model") as error:
        RunCheckpointer(tmp_path, bigger.to_dict()).load_latest(
            target.model, torch.optim.Adam(target.model.parameters()), None
        )
    assert all(torch.equal(a, b) for a, b in zip(before, target.model.parameters(), strict=True))
    checkpoint = RunCheckpointer(tmp_path, DEBUG.to_dict()).latest()
    assert str(error.value) == (
        f"The checkpoint {checkpoint} was written by a run with another configuration "
        "(differs in: model). The checkpoint has model.belief_size=16; this run "
        "model.belief_size=32. Resume with the same configuration, or start a new run directory."
    )
    two = dataclasses.replace(bigger, seed=3)
    with pytest.raises(CheckpointMismatchError, match=r"\(differs in: model, seed\)\."):
        RunCheckpointer(tmp_path, two.to_dict()).read_state()


@pytest.mark.parametrize(
    ("section", "change"),
    [
        ("env", lambda c: dataclasses.replace(c, env=dataclasses.replace(c.env, action_repeat=2))),
        (
            "model",
            lambda c: dataclasses.replace(c, model=dataclasses.replace(c.model, state_size=5)),
        ),
        (
            "replay",
            lambda c: dataclasses.replace(
                c, replay=dataclasses.replace(c.replay, sequence_length=6)
            ),
        ),
        ("optim", lambda c: dataclasses.replace(c, optim=dataclasses.replace(c.optim, lr=5e-4))),
        ("seed", lambda c: dataclasses.replace(c, seed=1)),
    ],
)
def test_resume_refuses_a_checkpoint_that_differs_in_each_section(tmp_path, section, change):
    agent = build_agent(DEBUG)
    RunCheckpointer(tmp_path, DEBUG.to_dict()).save(
        TrainState(), agent.model, torch.optim.Adam(agent.model.parameters()), None
    )
    with pytest.raises(CheckpointMismatchError, match=f"differs in: {section}\\)"):
        RunCheckpointer(tmp_path, change(DEBUG).to_dict()).read_state()
    # Sections a resumed run may change (planner, episode budget, logging) are accepted.
    free = dataclasses.replace(
        DEBUG,
        planner=dataclasses.replace(DEBUG.planner, name="cem"),
        collect=dataclasses.replace(DEBUG.collect, total_episodes=9),
    )
    assert RunCheckpointer(tmp_path, free.to_dict()).read_state() == TrainState()


def test_a_checkpoint_written_before_a_config_field_existed_resumes_with_its_default(tmp_path):
    from gradcem_torchrl.training.checkpointing import check_config
    from gradcem_torchrl.training.inference import load_config

    agent = build_agent(DEBUG)
    older = DEBUG.to_dict()
    del older["model"]["kl_balance"]  # added after such checkpoints were written
    RunCheckpointer(tmp_path, older).save(
        TrainState(), agent.model, torch.optim.Adam(agent.model.parameters()), None
    )
    assert RunCheckpointer(tmp_path, DEBUG.to_dict()).read_state() == TrainState()
    balanced = dataclasses.replace(DEBUG, model=dataclasses.replace(DEBUG.model, kl_balance=0.8))
    message = r"differs in: model\)\. The checkpoint has model\.kl_balance=None; this run "
    with pytest.raises(CheckpointMismatchError, match=message + r"model\.kl_balance=0\.8\."):
        RunCheckpointer(tmp_path, balanced.to_dict()).read_state()
    newer = DEBUG.to_dict()
    newer["model"]["from_the_future"] = 1
    RunCheckpointer(tmp_path / "newer", newer).save(
        TrainState(), agent.model, torch.optim.Adam(agent.model.parameters()), None
    )
    with pytest.raises(CheckpointMismatchError, match="configuration this version cannot read"):
        RunCheckpointer(tmp_path / "newer", DEBUG.to_dict()).read_state()
    with pytest.raises(ValueError, match=r"cannot read \(Unknown field\(s\) 'from_the_future'"):
        load_config(tmp_path / "newer")
    # Only the sections a resume must share are read: another version's planner field is
    # not this check's business (load_config, above, names it).
    newer_planner = DEBUG.to_dict()
    newer_planner["planner"]["from_the_future"] = 1
    assert check_config(newer_planner, DEBUG.to_dict(), tmp_path) is None
    # A to_dict() holds tuples (gymnasium_kwargs' pairs) where the checkpoint's JSON has lists.
    env = dataclasses.replace(DEBUG.env, task="Pendulum-v1", gymnasium_kwargs=(("g", 9.81),))
    pendulum = dataclasses.replace(DEBUG, env=env).to_dict()
    assert check_config(json.loads(json.dumps(pendulum)), pendulum, tmp_path) is None


def test_resume_without_checkpoint_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="No checkpoint to resume from"):
        train(DEBUG, tmp_path / "empty", resume=True)
    # A folder that is no checkpoint (another name) is not one; an unreadable checkpoint
    # folder, even the only one (step 0), is damage, named.
    rotation = tmp_path / "rotation"
    (rotation / "notes").mkdir(parents=True)
    checkpointer = RunCheckpointer(rotation, DEBUG.to_dict())
    with pytest.raises(FileNotFoundError, match="No checkpoint to resume from"):
        checkpointer.read_state()
    (rotation / "checkpoint-000000000000").mkdir()
    with pytest.raises(CheckpointCorruptError) as error:
        checkpointer.read_state()
    assert str(error.value) == (
        f"{rotation / 'checkpoint-000000000000'} (step 0) is newer than the last readable "
        "checkpoint (None) but has no manifest. If it is damaged, delete it to resume from "
        "the older one (one written by a newer version loads with that version)."
    )


def test_a_fresh_run_never_mixes_with_an_existing_one_and_resume_needs_more_episodes(tmp_path):
    run = tmp_path / "run"
    train(DEBUG, run)
    files = sorted(str(path) for path in run.rglob("*") if "buffer" not in path.parts)
    with pytest.raises(FileExistsError, match="already holds a training run"):
        train(DEBUG, run)
    with pytest.raises(ValueError, match="has collected 4 episodes already"):
        train(DEBUG, run, resume=True)  # total_episodes = 4: nothing left to collect
    assert sorted(str(path) for path in run.rglob("*") if "buffer" not in path.parts) == files


def _fake_episodes(episodes: int, length: int) -> TensorDict:
    total = episodes * length
    traj = torch.arange(episodes).repeat_interleave(length)
    step = torch.arange(length).repeat(episodes)
    done = (step == length - 1).unsqueeze(-1)
    return TensorDict(
        {
            "action": torch.zeros(total, 1),
            ("next", "observation"): torch.stack([traj, step], -1).float(),
            ("next", "reward"): torch.zeros(total, 1),
            ("next", "done"): done,
            TRAJ_KEY: traj,
        },
        [total],
    )


def test_replay_slices_never_cross_episodes(tmp_path):
    config = ReplayConfig(capacity=200, batch_sequences=16, sequence_length=6, memmap=True)
    buffer = build_replay_buffer(config, tmp_path / "buffer")
    buffer.extend(_fake_episodes(5, 9))
    for _ in range(20):
        batch = buffer.sample().reshape(16, 6)
        obs = batch["next", "observation"]
        assert (obs[..., 0] == obs[:, :1, 0]).all()  # one trajectory per slice
        assert (obs[:, 1:, 1] - obs[:, :-1, 1] == 1).all()  # consecutive steps
        assert (batch[TRAJ_KEY] == obs[..., 0].long()).all()


def test_cli_overrides_are_a_new_config():
    args = train_cli.parse_args(
        ["--preset", "debug", "--run-dir", "r", "--planner", "cem", "--episodes", "7", "--resume"]
    )
    config = train_cli.build_config(PRESETS["debug"], args)
    assert config.planner.name == "cem" and config.collect.total_episodes == 7 and args.resume
    assert PRESETS["debug"].planner.name == "gradcem"
    assert str(args.run_dir) == "r"
    assert config.record.enabled
    args = train_cli.parse_args(["--preset", "debug", "--run-dir", "r", "--no-record"])
    assert not train_cli.build_config(PRESETS["debug"], args).record.enabled


def test_cli_env_overrides_keep_the_presets_other_env_fields():
    preset = dataclasses.replace(
        PRESETS["debug"], env=dataclasses.replace(PRESETS["debug"].env, action_repeat=4)
    )
    args = train_cli.parse_args(
        ["--run-dir", "r", "--pixels", "--task", "reacher-easy", "--settings", "authors"]
    )
    config = train_cli.build_config(preset, args)
    assert config.env == dataclasses.replace(preset.env, task="reacher-easy", from_pixels=True)
    assert config.env.action_repeat == 4
    assert (
        config.planner.rank == "stale"
        and config.planner.num_candidates == preset.planner.num_candidates
    )


def test_cli_model_loss_flags_set_the_model_config_and_bad_values_are_refused(tmp_path, capsys):
    flags = ["--preset", "debug", "--run-dir", "r", "--kl-balance", "0.8", "--free-nats", "1"]
    args = train_cli.parse_args([*flags, "--reward-weight", "10"])
    model = train_cli.build_config(PRESETS["debug"], args).model
    assert (model.kl_balance, model.free_nats, model.reward_weight) == (0.8, 1.0, 10.0)
    assert model.belief_size == PRESETS["debug"].model.belief_size  # the rest as the preset
    unchanged = train_cli.parse_args(["--preset", "debug", "--run-dir", "r"])
    assert train_cli.build_config(PRESETS["debug"], unchanged).model == PRESETS["debug"].model
    balanced = dataclasses.replace(DEBUG, model=dataclasses.replace(DEBUG.model, kl_balance=0.8))
    off = train_cli.parse_args(["--preset", "debug", "--run-dir", "r", "--kl-balance", "none"])
    assert train_cli.build_config(balanced, off).model == DEBUG.model  # back to PlaNet's KL
    run = tmp_path / "run"
    with pytest.raises(SystemExit, match=r"train: error: kl_balance must be None or in \(0, 1\)"):
        train_cli.main(["--preset", "debug", "--run-dir", str(run), "--kl-balance", "1.5"])
    assert not run.exists()
    with pytest.raises(SystemExit):
        train_cli.parse_args(["--run-dir", "r", "--reward-weight", "heavy"])
    assert "--reward-weight: invalid float value: 'heavy'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        train_cli.parse_args(["--run-dir", "r", "--kl-balance", "off"])
    assert "--kl-balance: expected a number or none, got 'off'" in capsys.readouterr().err


def test_bad_training_inputs():
    with pytest.raises(ValueError, match="unknown task"):
        EnvConfig(task="cartpole-fly")
    with pytest.raises(ValueError, match="seed_episodes"):
        dataclasses.replace(DEBUG, collect=dataclasses.replace(DEBUG.collect, seed_episodes=0))
    with pytest.raises(ValueError, match="Unknown configuration section"):
        config_from_dict({"envs": {}})


def test_evaluate_a_trained_run_with_another_planner(tmp_path):
    from pipelines import evaluate as evaluate_cli

    run = tmp_path / "run"
    train(DEBUG, run)
    out = tmp_path / "eval.json"
    result = evaluate_cli.main(
        [
            str(run),
            "--planner",
            "cem",
            "--num-candidates",
            "20",
            "--episodes",
            "2",
            "--json",
            str(out),
        ]
    )
    saved = json.loads(out.read_text())
    assert saved["planner"]["name"] == "cem" and saved["planner"]["num_candidates"] == 20
    assert saved["return_mean"] == pytest.approx(result["return_mean"])
    assert saved["planning_ms"] > 0 and saved["return_std"] >= 0
    # A horizon longer than the 20-step episodes: nothing to compare, null in strict JSON.
    evaluate_cli.main([str(run), "--planning-horizon", "25", "--json", str(out)])

    def refuse(constant):
        raise AssertionError(f"{constant} is not JSON")

    saved = json.loads(out.read_text(), parse_constant=refuse)
    assert saved["prediction"]["steps"] == 0 and saved["prediction"]["gap_mean"] is None


def test_evaluate_rejects_a_folder_without_checkpoints(tmp_path):
    from pipelines import evaluate as evaluate_cli

    with pytest.raises(SystemExit, match=r"evaluate: error: .* neither a checkpoint nor a folder"):
        evaluate_cli.main([str(tmp_path)])
    with pytest.raises(SystemExit, match="evaluate: error: No such checkpoint"):
        evaluate_cli.main([str(tmp_path / "missing")])


def _small_trainer(tmp_path, store_keys):
    from gradcem_torchrl.training import LoopSettings, Trainer, TrainState

    agent = build_agent(DEBUG)
    return Trainer(
        collector=[],
        buffer=build_replay_buffer(DEBUG.replay, tmp_path / "buffer"),
        model=agent.model,
        loss=torch.nn.Identity(),
        optimizer=torch.optim.Adam(agent.model.parameters()),
        loggers=[],
        settings=LoopSettings(1, 1, 1, 4, 1.0),
        state=TrainState(),
        store_keys=store_keys,
    )


def test_a_batch_without_the_model_keys_is_a_clear_error(tmp_path):
    keys = ["action", ("next", "pixels"), ("next", "reward"), ("next", "done"), TRAJ_KEY]
    trainer = _small_trainer(tmp_path, keys)
    batch = _fake_episodes(1, 10)
    with pytest.raises(KeyError, match=r"lacks \[\('next', 'pixels'\)\]"):
        trainer.store(batch, seconds=1.0)
    assert len(trainer.buffer) == 0


def test_a_batch_with_nan_rewards_is_refused_before_it_is_stored(tmp_path):
    keys = ["action", ("next", "observation"), ("next", "reward"), ("next", "done"), TRAJ_KEY]
    trainer = _small_trainer(tmp_path, keys)
    batch = _fake_episodes(1, 10)
    batch["next", "reward"][3] = float("nan")
    with pytest.raises(FloatingPointError, match=r"NaN or infinite values in \[\('next', 'rew"):
        trainer.store(batch, seconds=1.0)
    assert len(trainer.buffer) == 0 and trainer.state.episodes == 0


def test_a_gymnasium_task_that_ends_early_trains_with_its_termination_turned_off(tmp_path):
    run = tmp_path / "hopper"
    hopper = ["--preset", "debug", "--task", "Hopper-v5", "--no-tensorboard", "--run-dir"]
    with pytest.raises(ValueError, match=r"--gymnasium-kwarg terminate_when_unhealthy=false"):
        train_cli.main([*hopper, str(tmp_path / "falls")])
    train_cli.main([*hopper, str(run), "--gymnasium-kwarg", "terminate_when_unhealthy=false"])
    config = json.loads((run / "config.json").read_text())
    assert config["env"]["gymnasium_kwargs"] == [["terminate_when_unhealthy", False]]
    assert json.loads((run / "state.json").read_text())["episodes"] == DEBUG.collect.total_episodes
    # resumed with the run's own kwargs (not the preset's none: Hopper would fall again)
    train_cli.main(["--resume", "--run-dir", str(run), "--episodes", "6", "--no-tensorboard"])
    assert json.loads((run / "state.json").read_text())["episodes"] == 6


def test_a_batch_in_which_an_episode_terminated_is_refused(tmp_path):
    keys = ["action", ("next", "observation"), ("next", "reward"), ("next", "done"), TRAJ_KEY]
    trainer = _small_trainer(tmp_path, keys)
    batch = _fake_episodes(1, 10)
    terminated = torch.zeros(10, 1, dtype=torch.bool)
    terminated[4] = True  # an env that ends an episode early (InvertedPendulum's fall)
    batch["next", "terminated"] = terminated
    with pytest.raises(ValueError, match="terminated 1 episode"):
        trainer.store(batch, seconds=1.0)
    assert len(trainer.buffer) == 0
    batch["next", "terminated"] = torch.zeros(10, 1, dtype=torch.bool)  # truncated only
    trainer.store(batch, seconds=1.0)
    assert len(trainer.buffer) == 10


def test_a_non_finite_loss_stops_training_before_the_optimizer_steps(tmp_path):
    from tensordict import TensorDict

    keys = ["action", ("next", "observation"), ("next", "reward"), ("next", "done"), TRAJ_KEY]
    trainer = _small_trainer(tmp_path, keys)
    trainer.buffer.extend(_fake_episodes(2, 10))
    weight = next(trainer.model.parameters())

    class Diverging(torch.nn.Module):  # finite once, then NaN
        def forward(self, batch):
            loss = weight.sum() * (float("nan") if trainer.state.updates else 1.0)
            return TensorDict({"loss": loss}, [])

    trainer.loss = Diverging()
    trainer.update(1)  # finite: taken
    before = [p.detach().clone() for p in trainer.model.parameters()]
    with pytest.raises(FloatingPointError, match=r"Update 2 was not taken: .*loss=nan"):
        trainer.update(1)
    assert trainer.state.updates == 1 and len(trainer.history) == 1
    after = list(trainer.model.parameters())
    assert all(torch.equal(a, b) for a, b in zip(before, after, strict=True))


@pytest.mark.parametrize("left_out", [("next", "done"), TRAJ_KEY])
def test_store_keys_without_ids_or_done_flags_are_refused(tmp_path, left_out):
    keys = ["action", ("next", "observation"), ("next", "reward"), ("next", "done"), TRAJ_KEY]
    trainer = _small_trainer(tmp_path, [key for key in keys if key != left_out])
    with pytest.raises(ValueError, match=re.escape(f"store_keys must include [{left_out!r}]")):
        trainer.store(_fake_episodes(1, 10), seconds=1.0)
    assert len(trainer.buffer) == 0
    trainer = _small_trainer(tmp_path / "all", keys)
    trainer.store(_fake_episodes(1, 10), seconds=1.0)  # all there: stored
    assert len(trainer.buffer) == 10


def test_episode_logs_match_the_buffer_and_do_not_change_training(tmp_path):
    from gradcem_torchrl.logging import read_episode

    recorded = train(DEBUG, tmp_path / "recorded")
    silent = dataclasses.replace(DEBUG, record=dataclasses.replace(DEBUG.record, enabled=False))
    unrecorded = train(silent, tmp_path / "silent")
    assert recorded.history == unrecorded.history
    assert not (tmp_path / "silent" / "episodes").exists()
    episode = read_episode(tmp_path / "recorded" / "episodes" / "recorded" / "episode_000003.mcap")
    stored = recorded.buffer[:]
    last = stored[stored[TRAJ_KEY] == stored[TRAJ_KEY].max()]
    assert torch.equal(episode["next", "observation"], last["next", "observation"])
    assert torch.equal(episode["action"], last["action"])
    assert episode["planner", "action_sequence"].shape == (20, 4, 1)  # H=4, A=1


def test_offline_training_from_logged_episodes(tmp_path):
    from gradcem_torchrl.training.offline import train_offline

    train(DEBUG, tmp_path / "online")
    logs = tmp_path / "online" / "episodes"
    trainer = train_offline(DEBUG, logs, tmp_path / "offline", updates=6, checkpoint_every=3)
    assert trainer.state.updates == 6 and len(trainer.history) == 6
    # Numbered by updates (no frames offline): the rotation keeps both, not one overwritten.
    names = sorted(path.name for path in (tmp_path / "offline" / "checkpoints").iterdir())
    assert names == ["checkpoint-000000000003", "checkpoint-000000000006"]
    assert len(trainer.buffer) == 6 * 20  # four collected and two evaluation episodes
    # The buffer holds exactly the logged steps.
    from gradcem_torchrl.logging import read_episode
    from gradcem_torchrl.world_model import PlaNetLoss

    logged = [read_episode(path) for path in sorted(logs.rglob("*.mcap"))]
    stored = trainer.buffer[:]
    for key in (("next", "observation"), "action", ("next", "reward")):
        expected = torch.cat([episode[key] for episode in logged])
        assert torch.equal(torch.unique(stored[key], dim=0), torch.unique(expected, dim=0)), key
    # The updates fit the model to them: the loss of one fixed episode went down.
    torch.manual_seed(DEBUG.seed)
    untrained = build_agent(DEBUG).model  # what train_offline started from
    batch = logged[2][:8].unsqueeze(0)  # [1, 8]
    with torch.no_grad():
        before = float(PlaNetLoss(untrained)(batch)["loss_reconstruction"])
        after = float(PlaNetLoss(trainer.model)(batch)["loss_reconstruction"])
    assert after < before
    more = train_offline(DEBUG, logs, tmp_path / "offline", updates=8, resume=True)
    assert more.state.updates == 8 and len(more.history) == 2
    with pytest.raises(ValueError, match="has made 8 updates already: --updates is the run's"):
        train_offline(DEBUG, logs, tmp_path / "offline", updates=8, resume=True)
    # Logs of another task with the same shapes (cartpole-balance's are swingup's) are refused
    # by the task their files record, before a folder is made.
    other_task = dataclasses.replace(DEBUG.env, task="cartpole-balance")
    balance = dataclasses.replace(DEBUG, env=other_task)
    with pytest.raises(ValueError, match=r"recorded on cartpole-swingup \(dmc\); this run trains"):
        train_offline(balance, logs, tmp_path / "balance", updates=2)
    assert not (tmp_path / "balance").exists()
    # The command line of the README: --offline LOGS --updates N.
    cli = tmp_path / "offline-cli"
    train_cli.main(
        ["--preset", "debug", "--run-dir", str(cli), "--offline", str(logs), "--updates", "4"]
    )
    latest = RunCheckpointer(cli / "checkpoints", DEBUG.to_dict()).read_state()
    assert latest.updates == 4 and latest.episodes == 0
    # The offline model acts in the real env as an online one does (pipelines.evaluate).
    from pipelines import evaluate as evaluate_cli

    result = evaluate_cli.main([str(cli), "--episodes", "1", "--json", str(tmp_path / "e.json")])
    assert len(result["returns"]) == 1 and result["planning_ms"] > 0
    assert json.loads((tmp_path / "e.json").read_text())["returns"] == result["returns"]


def test_offline_training_shows_the_conversion_and_the_updates_progress(tmp_path, capsys):
    from gradcem_torchrl.training.offline import train_offline

    train(DEBUG, tmp_path / "online")
    capsys.readouterr()
    shown = dataclasses.replace(DEBUG, log=dataclasses.replace(DEBUG.log, progress_bar=True))
    trainer = train_offline(
        shown,
        tmp_path / "online" / "episodes",
        tmp_path / "offline",
        updates=25,
        checkpoint_every=20,
    )
    err = capsys.readouterr().err
    assert re.search(r"episodes: 100%.* 6/6", err)  # the conversion, file by file
    assert re.search(r"100%.* 25/25 .*update", err) and "10/25" in err  # as they are made
    # The checkpoints are where they were before the bar: every 20 updates and at the end.
    names = sorted(path.name for path in (tmp_path / "offline" / "checkpoints").iterdir())
    assert names == ["checkpoint-000000000020", "checkpoint-000000000025"]
    assert trainer.state.updates == 25


def test_exported_checkpoint_is_small_and_evaluates(tmp_path):
    from pipelines import evaluate as evaluate_cli
    from pipelines import export

    train(DEBUG, tmp_path / "run")
    out = export.main([str(tmp_path / "run"), str(tmp_path / "shipped")])
    components = sorted(p.name.split("-", 1)[1] for p in (out / "components").iterdir())
    assert components == ["agent", "config", "model", "state"]
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    full = max(tmp_path.glob("run/checkpoints/checkpoint-*"))
    assert size < sum(p.stat().st_size for p in full.rglob("*") if p.is_file()) / 2
    assert size < 200_000  # the debug model, its config and counters: no optimiser, no buffer
    result = evaluate_cli.main([str(out), "--episodes", "1"])
    assert result["checkpoint"] == str(out)
    with pytest.raises(SystemExit, match="exists"):
        export.main([str(tmp_path / "run"), str(out)])


def test_a_runs_evaluations_act_in_eval_mode_and_training_goes_on_in_train_mode(
    tmp_path, monkeypatch
):
    # In train mode a pixel model adds dequantisation noise to what it observes: a run's
    # own evaluations must measure the policy pipelines.evaluate measures (eval mode).
    from torchrl.envs.utils import ExplorationType, exploration_type

    from gradcem_torchrl.world_model import PlaNetPolicy

    seen, forward = [], PlaNetPolicy.forward

    def recording(self, tensordict):
        seen.append((exploration_type() == ExplorationType.DETERMINISTIC, self.model.training))
        return forward(self, tensordict)

    monkeypatch.setattr(PlaNetPolicy, "forward", recording)
    trainer = train(DEBUG, tmp_path / "run")
    assert trainer.state.evaluations >= 1
    evaluating = {training for deterministic, training in seen if deterministic}
    assert evaluating == {False}
    assert True in {training for deterministic, training in seen if not deterministic}
    assert trainer.loss.training  # back in train mode for the updates after


def test_the_shipped_checkpoint_loads_and_plans():
    from pathlib import Path

    from torchrl.checkpoint import Checkpoint

    from gradcem_torchrl.training import evaluate
    from gradcem_torchrl.training.builders import build_env
    from gradcem_torchrl.training.inference import load_agent

    shipped = Path(__file__).parents[1] / "checkpoints" / "cartpole-swingup"
    config, agent = load_agent(shipped)
    for section in ("env", "model", "planner", "collect", "replay", "optim", "seed"):
        assert getattr(config, section) == getattr(PRESETS["cpu"], section), section
    state: dict = {}
    Checkpoint(state=state).load(shipped, components=["state"])
    assert state["episodes"] == 60 and state["updates"] == 2800
    env = build_env(config.env, agent.policy, seed=0)
    metrics, rollouts = evaluate(agent.policy, env, episodes=1, max_steps=16)
    env.close()
    assert rollouts[0].batch_size == (16,) and metrics["planning_ms"] > 0
    assert rollouts[0]["planner", "action_sequence"].shape == (16, 12, 1)
    # The weights are the trained ones: the real steps are predicted far better than by the
    # same network untrained.
    from gradcem_torchrl.world_model import PlaNetLoss, PlaNetWorldModel

    torch.manual_seed(0)
    untrained = PlaNetWorldModel(agent.model.config)
    batch = rollouts[0].unsqueeze(0)
    with torch.no_grad():
        trained_error = float(PlaNetLoss(agent.model)(batch)["loss_reconstruction"])
        untrained_error = float(PlaNetLoss(untrained)(batch)["loss_reconstruction"])
    assert trained_error < 0.2 * untrained_error


@pytest.mark.parametrize("seed", [-1, 2**31, 2**70])
def test_out_of_range_seeds_are_a_message_not_a_traceback(seed, capsys):
    with pytest.raises(SystemExit, match="seed must be in"):
        train_cli.main(["--preset", "debug", "--run-dir", "r", "--seed", str(seed)])


def test_resume_refuses_a_damaged_checkpoint_and_an_unreadable_newer_one(tmp_path):
    from gradcem_torchrl.training.checkpointing import CheckpointCorruptError

    run = tmp_path / "run"
    train(DEBUG, run)
    more = dataclasses.replace(DEBUG, collect=dataclasses.replace(DEBUG.collect, total_episodes=6))
    latest = RunCheckpointer(run / "checkpoints", more.to_dict()).latest()
    tensor = sorted((latest / "components").glob("*model*/state/*.memmap"))[0]
    tensor.write_bytes(tensor.read_bytes()[:-8])  # a truncated tensor file
    with pytest.raises(CheckpointCorruptError, match=r"changed or truncated .*\.memmap"):
        train(more, run, resume=True)
    (latest / "manifest.json").unlink()  # now the newest folder is no checkpoint at all
    with pytest.raises(CheckpointCorruptError, match="newer than the last readable checkpoint"):
        train(more, run, resume=True)
    shutil.rmtree(latest)  # the user's way out: the previous checkpoint resumes
    resumed = train(more, run, resume=True)
    assert resumed.state.episodes == 6


def _csv_rows(run) -> dict[str, list[str]]:
    """Each scalar file's steps (the first column), by file name."""
    return {
        str(path.relative_to(run)): [line.split(",")[0] for line in path.read_text().splitlines()]
        for path in sorted((run / "logs").rglob("*.csv"))
    }


def test_a_kill_between_checkpoints_leaves_no_duplicate_and_no_skipped_work(tmp_path, monkeypatch):
    reference = train(DEBUG, tmp_path / "uninterrupted")
    save = RunCheckpointer.save

    def die_before_the_third_checkpoint(self, state, *args):
        if state.episodes == 3:
            raise Killed  # after episode 3 was recorded and logged, before its checkpoint
        return save(self, state, *args)

    monkeypatch.setattr(RunCheckpointer, "save", die_before_the_third_checkpoint)
    with pytest.raises(Killed):
        train(DEBUG, tmp_path / "killed")
    monkeypatch.setattr(RunCheckpointer, "save", save)
    run = tmp_path / "killed"
    # The last checkpoint is episode 2's: the evaluation due after it had run.
    assert (run / "episodes" / "killed" / "episode_000002.mcap").exists()
    resumed = train(DEBUG, run, resume=True)
    assert resumed.state.episodes == 4 and resumed.state.evaluations == 2
    assert resumed.state.updates == reference.state.updates
    listed = sorted(p.name for p in (run / "episodes" / "killed").glob("*.mcap"))
    assert listed == [f"episode_{i:06d}.mcap" for i in range(4)] + [
        "eval_000000.mcap",
        "eval_000001.mcap",
    ]
    aside = sorted(p.name for p in (run / "episodes" / "killed").glob("*.after-checkpoint"))
    assert aside == ["episode_000002.mcap.after-checkpoint", "eval_000000.mcap.after-checkpoint"]
    reference_rows = _csv_rows(tmp_path / "uninterrupted")
    assert _csv_rows(run) == reference_rows  # the same rows at the same steps, none twice
    assert list((run / "logs").rglob("*.csv.after-checkpoint"))  # the cut rows, kept
    # TensorBoard shows what the CSVs hold: the killed session's events are set aside.
    assert _tensorboard_steps(run) == _tensorboard_steps(tmp_path / "uninterrupted")
    assert list((run / "tensorboard.after-checkpoint").glob("events.out.tf-events-after-*"))
    from tensorboard.backend.event_processing.plugin_event_multiplexer import EventMultiplexer

    runs = EventMultiplexer().AddRunsFromDirectory(str(run)).Runs()
    assert list(runs) == ["tensorboard"]  # the set-aside events are not listed as a run


def test_tensorboard_switched_on_at_a_resume_shows_the_earlier_steps_too(tmp_path, monkeypatch):
    reference = tmp_path / "uninterrupted"
    train(DEBUG, reference)
    quiet = dataclasses.replace(DEBUG, log=dataclasses.replace(DEBUG.log, tensorboard=False))
    run = tmp_path / "killed"
    run_until_killed_after_checkpoint(monkeypatch, lambda: train(quiet, run), episodes=3)
    assert not (run / "tensorboard").exists()
    train(DEBUG, run, resume=True)  # log.tensorboard is not a section a resume checks
    assert _tensorboard_steps(run) == _tensorboard_steps(reference)


def _tensorboard_steps(run) -> dict[str, list[int]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run / "tensorboard"))
    events.Reload()
    return {
        tag: [event.step for event in events.Scalars(tag)]
        for tag in sorted(events.Tags()["scalars"])
    }


def test_an_evaluation_due_after_a_checkpoint_runs_after_a_kill_there(tmp_path, monkeypatch):
    # An evaluation is due after episode 2's updates, which the kill comes before.
    kill_after_checkpoint(monkeypatch, tmp_path / "killed", episodes=2)
    resumed = train(DEBUG, tmp_path / "killed", resume=True)
    assert resumed.state.evaluations == 2  # after episodes 2 and 4
    steps = _csv_rows(tmp_path / "killed")["logs/scalars/eval/return_mean.csv"]
    assert steps == ["40", "80"]


def test_a_crash_mid_episode_keeps_the_steps_made_so_far(tmp_path, monkeypatch):
    import warnings

    from gradcem_torchrl.logging import read_episode_log
    from gradcem_torchrl.world_model import PlaNetPolicy

    forward, calls = PlaNetPolicy.forward, {"n": 0}

    def crash_in_the_first_planned_episode(self, tensordict):
        calls["n"] += 1
        # Call 1 is the collector's dry run, the seed episodes act at random, calls 2-21 are
        # the evaluation after them (kept whole), so call 28 is step 7 of episode 2.
        if calls["n"] == 28:
            raise Killed
        return forward(self, tensordict)

    monkeypatch.setattr(PlaNetPolicy, "forward", crash_in_the_first_planned_episode)
    config = dataclasses.replace(DEBUG, record=dataclasses.replace(DEBUG.record, flush_every=2))
    with pytest.raises(Killed):
        train(config, tmp_path / "run")
    folder = tmp_path / "run" / "episodes" / "run"
    names = sorted(p.name for p in folder.iterdir())
    assert names == [
        "episode_000000.mcap",
        "episode_000001.mcap",
        "episode_000002.mcap.part",
        "eval_000000.mcap",
    ]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        log = read_episode_log(folder / "episode_000002.mcap.part")
    assert log.steps == 6  # every step the env made before the crash
    assert log.data["planner", "action_sequence"].shape == (6, 4, 1)


def test_a_folder_whose_run_died_before_any_checkpoint_or_log_is_free(tmp_path):
    from gradcem_torchrl.training.layout import RunFolder

    run = RunFolder(tmp_path / "run")
    run.root.mkdir()
    run.config_file.write_text("{}")  # written before a crash at start-up
    assert not run.holds_a_run()
    (run.logs / "scalars").mkdir(parents=True)
    (run.logs / "scalars" / "loss.csv").write_text("0,1.0\n")
    assert run.holds_a_run()


def test_a_checkpoint_config_with_the_old_planner_names_loads_under_the_new_ones():
    from gradcem_torchrl.training.config import config_from_dict

    old = {"planner": {"name": "cem", "horizon": 7, "iterations": 3, "candidates": 30, "top_k": 5}}
    planner = config_from_dict(old).planner
    assert (planner.planning_horizon, planner.optim_steps, planner.num_candidates) == (7, 3, 30)
    with pytest.raises(ValueError, match=r"Unknown field\(s\) 'horizons' in .* 'planner'"):
        config_from_dict({"planner": {"horizons": 7}})
    with pytest.raises(ValueError, match="section 'model' must be a mapping, got NoneType"):
        config_from_dict({"model": None})


def test_a_checkpoint_loads_without_building_an_env_and_an_older_one_probes(tmp_path, monkeypatch):
    from gradcem_torchrl.training import builders
    from gradcem_torchrl.training.agent import AgentSpec
    from gradcem_torchrl.training.inference import load_agent, read_agent_spec

    agent = build_agent(DEBUG)
    # cartpole-swingup's state: 5 numbers; one action in [-1, 1].
    assert agent.spec == AgentSpec(agent.model.config, (-1.0,), (1.0,))
    assert (agent.model.config.observation, agent.model.config.observation_dim) == ("vector", 5)
    optimizer = torch.optim.Adam(agent.model.parameters())
    with_spec = RunCheckpointer(tmp_path / "new", DEBUG.to_dict(), agent=agent.spec.to_dict())
    with_spec.save(TrainState(), agent.model, optimizer, None)
    RunCheckpointer(tmp_path / "old", DEBUG.to_dict()).save(
        TrainState(), agent.model, optimizer, None
    )
    assert read_agent_spec(with_spec.latest()) == agent.spec
    assert read_agent_spec(RunCheckpointer(tmp_path / "old", {}).latest()) is None
    built = []
    real_make_env = builders.make_env
    monkeypatch.setattr(
        builders, "make_env", lambda *a, **k: built.append(1) or real_make_env(*a, **k)
    )
    for folder, probes in (("new", 0), ("old", 1)):
        built.clear()
        _, loaded = load_agent(tmp_path / folder)
        assert len(built) == probes, folder
        assert loaded.spec == agent.spec
        saved, restored = agent.model.state_dict(), loaded.model.state_dict()
        assert (
            all(torch.equal(saved[k], restored[k]) for k in saved)
            and saved.keys() == restored.keys()
        )


def test_a_checkpoint_write_that_dies_midway_leaves_the_previous_one_latest(tmp_path, monkeypatch):
    agent = build_agent(DEBUG)
    optimizer = torch.optim.Adam(agent.model.parameters())
    checkpointer = RunCheckpointer(tmp_path, DEBUG.to_dict())
    first = checkpointer.save(TrainState(episodes=1, frames=20), agent.model, optimizer, None)

    def dies(*args, **kwargs):
        raise OSError("disk full")

    # Components are written in name order into a staging folder: config and model are on
    # disk when the optimiser's write fails.
    monkeypatch.setattr(torch.optim.Adam, "state_dict", dies)
    with pytest.raises(OSError, match="disk full"):
        checkpointer.save(TrainState(episodes=2, frames=40), agent.model, optimizer, None)
    monkeypatch.undo()
    assert checkpointer.latest() == first
    assert [p.name for p in tmp_path.iterdir()] == [first.name]  # no staging folder left
    assert checkpointer.read_state().frames == 20


def test_checksums_name_every_missing_and_changed_file(tmp_path):
    import hashlib

    from gradcem_torchrl.training.checkpointing import (
        CheckpointCorruptError,
        verify_checksums,
        write_checksums,
    )

    folder = tmp_path / "checkpoint"
    (folder / "components").mkdir(parents=True)
    files = {"manifest.json": b"{}", "components/a.bin": b"\x00" * 3, "components/b.bin": b"b"}
    for name, data in files.items():
        (folder / name).write_bytes(data)
    written = write_checksums(folder)
    assert written == folder / "checksums.json"
    assert json.loads(written.read_text()) == {
        name: hashlib.sha256(data).hexdigest() for name, data in files.items()
    }
    assert [p.name for p in folder.iterdir() if p.name.startswith(".")] == []  # no temp file
    verify_checksums(folder)
    (folder / "extra.txt").write_text("added later")
    verify_checksums(folder)  # an added file is not read by anything
    (folder / "components" / "a.bin").write_bytes(b"\x00" * 2)  # truncated
    (folder / "components" / "b.bin").unlink()
    with pytest.raises(CheckpointCorruptError) as error:
        verify_checksums(folder)
    assert str(error.value) == (
        f"{folder} is damaged: missing components/b.bin; changed or truncated "
        "components/a.bin. Delete it to resume from the previous checkpoint."
    )
    (folder / "components" / "c.bin").write_bytes(b"c")
    write_checksums(folder)
    (folder / "components" / "b.bin").write_bytes(b"b")
    (folder / "components" / "a.bin").unlink()
    (folder / "components" / "c.bin").unlink()
    with pytest.raises(CheckpointCorruptError) as error:
        verify_checksums(folder)
    assert str(error.value) == (  # one kind of damage only, every file named
        f"{folder} is damaged: missing components/a.bin, components/c.bin. Delete it to "
        "resume from the previous checkpoint."
    )
    (folder / "components" / "a.bin").write_bytes(b"\x01")
    (folder / "components" / "c.bin").write_bytes(b"C")
    with pytest.raises(CheckpointCorruptError) as error:
        verify_checksums(folder)
    assert str(error.value) == (
        f"{folder} is damaged: changed or truncated components/a.bin, components/c.bin. "
        "Delete it to resume from the previous checkpoint."
    )


def test_checksums_refuse_a_damaged_or_missing_manifest(tmp_path):
    from gradcem_torchrl.training.checkpointing import (
        CheckpointCorruptError,
        verify_checksums,
        write_checksums,
    )

    folder = tmp_path / "checkpoint"
    folder.mkdir()
    (folder / "manifest.json").write_text("{}")
    write_checksums(folder)
    verify_checksums(folder)
    (folder / "checksums.json").write_text("{not json")
    with pytest.raises(CheckpointCorruptError, match=r"checksums\.json is unreadable"):
        verify_checksums(folder)
    (folder / "checksums.json").unlink()
    with pytest.raises(CheckpointCorruptError) as error:
        verify_checksums(folder)
    assert str(error.value) == (
        f"{folder} has no checksums.json: it was interrupted while being written (or "
        "predates checksums). Delete it to resume from the previous checkpoint."
    )


def test_log_sizes_and_rotation_steps():
    from pathlib import Path

    from gradcem_torchrl.training.checkpointing import log_sizes
    from gradcem_torchrl.training.rotation import checkpoint_step as _step

    assert log_sizes(None) == {} and log_sizes(Path("/nonexistent")) == {}
    assert _step(Path("checkpoint-000000000080"), "checkpoint-") == 80
    assert _step(Path("checkpoint-000000000080.torchrl"), "checkpoint-") == 80
    assert _step(Path(".checkpoint-000000000080.stage-ab12"), "checkpoint-") == -1
    assert _step(Path("checkpoint-latest"), "checkpoint-") == -1
    assert _step(Path("snapshots-000000000080"), "checkpoint-") == -1  # another prefix


def test_log_sizes_are_the_bytes_of_every_csv(tmp_path):
    from gradcem_torchrl.training.checkpointing import log_sizes

    (tmp_path / "train").mkdir()
    (tmp_path / "train" / "loss.csv").write_text("1,2\n")
    (tmp_path / "eval.csv").write_text("1,2\n3,4\n")
    (tmp_path / "notes.txt").write_text("not a log")
    assert log_sizes(tmp_path) == {"eval.csv": 8, "train/loss.csv": 4}


def test_a_state_based_run_can_log_rendered_frames(tmp_path):
    from gradcem_torchrl.logging import read_episode

    run = tmp_path / "run"
    train_cli.main(
        ["--preset", "debug", "--run-dir", str(run), "--record-frames", "--episodes", "3"]
    )
    config = config_from_dict(json.loads((run / "config.json").read_text()))
    assert config.record.render_frames and not config.env.from_pixels
    for path in sorted((run / "episodes" / "run").glob("*.mcap")):
        episode = read_episode(path)
        assert episode["pixels"].shape == (20, 3, 64, 64), path.name
        assert episode["pixels"].dtype == torch.uint8 and int(episode["pixels"].max()) > 0
    # The model still reads the state vector, and the buffer holds no frames.
    assert build_agent(config).model.config.observation == "vector"
    checkpoint = max((run / "checkpoints").iterdir())
    assert "pixels" not in str(sorted(p.name for p in checkpoint.rglob("*")))


def test_a_run_killed_after_its_final_checkpoint_finishes_what_it_owed(tmp_path, monkeypatch):
    whole = train(DEBUG, tmp_path / "whole")
    run = tmp_path / "run"
    kill_after_checkpoint(monkeypatch, run, episodes=DEBUG.collect.total_episodes)
    killed = RunCheckpointer(run / "checkpoints", DEBUG.to_dict()).read_state()
    assert killed.episodes == 4 and killed.pending_updates == 3 and killed.pending_eval
    resumed = train(DEBUG, run, resume=True)  # collects nothing, makes the owed updates
    counters = ("episodes", "frames", "updates", "pending_updates", "evaluations", "pending_eval")
    assert [getattr(resumed.state, c) for c in counters] == [
        getattr(whole.state, c) for c in counters
    ]
    assert [h["loss"] for h in resumed.history] == pytest.approx(
        [h["loss"] for h in whole.history[-3:]], rel=1e-6
    )
    with pytest.raises(ValueError, match="collected 4 episodes already"):
        train(DEBUG, run, resume=True)  # now nothing is owed


def test_seed_episodes_that_fill_no_whole_batch_say_how_many_will_be_random(tmp_path):
    from gradcem_torchrl.logging import read_episode

    collect = dataclasses.replace(
        DEBUG.collect, seed_episodes=3, total_episodes=4, episodes_per_iteration=2
    )
    match = "3 seed episodes to collect .* so 4 episodes will be random"
    with pytest.warns(UserWarning, match=match):
        train(dataclasses.replace(DEBUG, collect=collect), tmp_path / "run")
    logged = sorted((tmp_path / "run" / "episodes" / "run").glob("episode_*.mcap"))
    assert len(logged) == 4  # what the warning said: all four random, none planned
    assert all(("planner", "action_sequence") not in read_episode(p).keys(True) for p in logged)


def test_exporting_onto_an_existing_path_is_refused_and_keeps_it(tmp_path):
    from gradcem_torchrl.training.inference import export_checkpoint

    out = tmp_path / "shipped"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="shipped exists: export to a new path"):
        export_checkpoint(tmp_path / "no-run", out)
    assert [p.name for p in out.iterdir()] == ["notes.txt"]


@pytest.mark.parametrize(
    ("section", "changes", "message"),
    [
        ("log", dict(every_updates=0), "log.every_updates must be an integer of at least 1"),
        ("eval", dict(episodes=0), "eval.episodes must be an integer of at least 1, got 0"),
        ("eval", dict(every_episodes=-1), "eval.every_episodes must be an integer of at least 0"),
        ("checkpoint", dict(keep_last=0), "checkpoint.keep_last must be an integer of at least"),
        ("replay", dict(sequence_length=21), r"sequence_length \(21\) is longer than an episode"),
        ("replay", dict(capacity=0), "replay.capacity must be an integer of at least 1, got 0"),
        ("replay", dict(capacity=10), r"replay.capacity \(10\) holds less than one episode"),
        ("replay", dict(batch_sequences=0), "replay.batch_sequences must be an integer of at"),
        ("replay", dict(sequence_length=1), "replay.sequence_length must be an integer of at"),
        # a negative clip flips the gradients (Adam would ascend the loss), zero erases them
        ("optim", dict(grad_clip=-1.0), "optim.grad_clip must be above 0, got -1.0"),
        ("optim", dict(grad_clip=0.0), "optim.grad_clip must be above 0, got 0.0"),
        ("optim", dict(lr=float("nan")), "optim.lr must be a finite number, got nan"),
        ("optim", dict(eps=0.0), "optim.eps must be above 0"),
        ("optim", dict(updates_per_iteration=-3), "optim.updates_per_iteration must be an"),
        ("collect", dict(episodes_per_iteration=0), "collect.episodes_per_iteration must be an"),
        ("collect", dict(total_episodes=-1), "collect.total_episodes must be an integer of at"),
        ("collect", dict(exploration_noise=-0.1), "collect.exploration_noise must be at least 0"),
    ],
)
def test_settings_that_would_fail_mid_run_are_refused_at_once(section, changes, message):
    unlimited = dataclasses.replace(DEBUG.optim, grad_clip=float("inf"))  # inf: no clipping
    assert dataclasses.replace(DEBUG, optim=unlimited).optim.grad_clip == float("inf")
    with pytest.raises(ValueError, match=message):
        dataclasses.replace(
            DEBUG, **{section: dataclasses.replace(getattr(DEBUG, section), **changes)}
        )


def test_a_second_rewind_keeps_the_files_the_first_set_aside(tmp_path):
    from gradcem_torchrl.training.rewind import rewind_episode_files

    episode = tmp_path / "episode_000002.mcap"
    for session in ("first killed session", "second killed session"):
        episode.write_text(session)
        rewind_episode_files(tmp_path, "episode", keep=2)
    aside = {p.name: p.read_text() for p in tmp_path.iterdir()}
    assert aside == {
        "episode_000002.mcap.after-checkpoint": "first killed session",
        "episode_000002.mcap.after-checkpoint-2": "second killed session",
    }


def test_a_rewind_sets_aside_recovered_episodes_and_a_recorder_numbers_after_them(tmp_path):
    # `replay recover` of a damaged episode_000003.mcap makes episode_000003.recovered.mcap
    # (the source becomes .orig): a resume from before episode 3 must not keep it beside
    # the episode it collects again.
    from gradcem_torchrl.logging import CollectorRecorder, RecorderConfig, RunInfo
    from gradcem_torchrl.training.rewind import rewind_episode_files

    names = ["episode_000001.mcap", "episode_000003.recovered.mcap", "episode_000003.mcap.orig"]
    for name in names:
        (tmp_path / "run" / name).parent.mkdir(exist_ok=True)
        (tmp_path / "run" / name).write_bytes(b"")
    recorder = CollectorRecorder(RecorderConfig(folder=tmp_path), RunInfo("run"))
    assert recorder._next_index == 4  # after the recovered one
    (tmp_path / "run" / "episode_000007.mcap.after-checkpoint").write_bytes(b"")
    recorder = CollectorRecorder(RecorderConfig(folder=tmp_path), RunInfo("run"))
    assert recorder._next_index == 4  # a file set aside takes no index
    moved = rewind_episode_files(tmp_path / "run", "episode", keep=2)
    assert [p.name for p in moved.files] == ["episode_000003.recovered.mcap.after-checkpoint"]


def test_a_new_run_refuses_an_env_seed_it_would_not_read(tmp_path):
    # The run seeds its envs from its own seed: env.seed would be recorded, never read.
    # Configs saved with one still load (evaluation, --resume).
    from gradcem_torchrl.training.config import config_from_dict

    config = dataclasses.replace(DEBUG, env=dataclasses.replace(DEBUG.env, seed=5))
    with pytest.raises(ValueError, match=r"env\.seed is 5, but a run seeds its environments"):
        train(config, tmp_path / "run")
    assert not (tmp_path / "run" / "config.json").exists()
    assert config_from_dict(config.to_dict()).env.seed == 5
