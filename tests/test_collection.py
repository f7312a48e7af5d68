"""Collection that scales out: TorchRL's multi-process collectors in the training pipeline.

The bookkeeping (run-unique trajectory ids, per-worker episode counts and file names) is
checked on small hand-made batches; the collectors themselves on the ``debug`` preset with
two worker processes, end to end (collect, train, checkpoint, resume) and for the weight
sync: a worker's next plan after ``update_policy_weights_`` uses the learner's new weights.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import warnings

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv

from gradcem_torchrl.envs import EnvConfig, make_env
from gradcem_torchrl.logging import RecorderConfig, RunInfo, read_episode
from gradcem_torchrl.training import PRESETS, build_agent, train
from gradcem_torchrl.training.builders import batched_env, build_replay_buffer
from gradcem_torchrl.training.checkpointing import TrainState
from gradcem_torchrl.training.collection import (
    CollectionPlan,
    WorkerEnvs,
    WorkerStamp,
    build_collector,
    worker_prefix,
)
from gradcem_torchrl.training.config import CollectConfig, ReplayConfig
from gradcem_torchrl.training.loop import LoopSettings, Trainer
from gradcem_torchrl.training.trajectories import (
    TRAJ_KEY,
    WORKER_KEY,
    renumber_trajectories,
    worker_episode_counts,
)
from pipelines import train as train_cli

DEBUG = PRESETS["debug"]


def _multi(collector: str, workers: int = 2, envs: int = 1, **collect):
    """The debug preset collected by ``workers`` processes, one batch per ``workers × envs``
    episodes with ``multisync`` (``envs`` with the asynchronous collectors)."""
    per_batch = workers * envs if collector == "multisync" else envs
    changes = {"episodes_per_iteration": per_batch, "total_episodes": 2 * per_batch, **collect}
    return dataclasses.replace(
        DEBUG,
        collect=dataclasses.replace(
            DEBUG.collect,
            collector=collector,
            workers=workers,
            envs_per_worker=envs,
            seed_episodes=per_batch,
            **changes,
        ),
    )


# --- configuration --------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"collector": "threads"}, "collect.collector must be one of single, multisync"),
        ({"workers": 0}, "must be at least 1, got 0 and 1"),
        ({"envs_per_worker": 0}, "must be at least 1, got 1 and 0"),
        ({"workers": 2}, "collect.workers=2 needs a multi-worker collector"),
        (
            {"collector": "multisync", "workers": 2, "episodes_per_iteration": 3},
            "(3) must be a multiple of the 2 environments that fill one batch with whole "
            "episodes (2 workers x 1 envs per worker): e.g. --episodes-per-iteration 2",
        ),
        (
            {"collector": "multiasync", "workers": 3, "envs_per_worker": 2},
            "(1) must be a multiple of the 2 environments that fill one batch with whole "
            "episodes (2 envs per worker, one worker per batch)",
        ),
    ],
)
def test_collect_config_refuses_what_cannot_run(fields, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        CollectConfig(**fields)


def test_envs_per_batch_counts_every_worker_only_when_synchronous():
    sync = CollectConfig(
        collector="multisync", workers=3, envs_per_worker=2, episodes_per_iteration=6
    )
    asynchronous = CollectConfig(
        collector="multiasync", workers=3, envs_per_worker=2, episodes_per_iteration=2
    )
    assert (sync.envs_per_batch, asynchronous.envs_per_batch) == (6, 2)


def test_command_line_sets_the_collection_fields():
    args = train_cli.parse_args(
        [
            *("--preset", "debug", "--run-dir", "x", "--collector", "multiasync"),
            *("--workers", "3", "--envs-per-worker", "2", "--episodes-per-iteration", "4"),
        ]
    )
    collect = train_cli.build_config(DEBUG, args).collect
    assert (collect.collector, collect.workers, collect.envs_per_worker) == ("multiasync", 3, 2)
    assert collect.episodes_per_iteration == 4
    with pytest.raises(SystemExit, match=r"collect\.workers=2 needs a multi-worker collector"):
        train_cli.main(["--preset", "debug", "--run-dir", "x", "--workers", "2"])


# --- trajectory ids and worker counts ------------------------------------------------------


def _steps(traj: list[list[int]], done: list[list[int]], worker: list[int] | None = None):
    ids = torch.tensor(traj)
    batch = TensorDict(
        {
            "collector": {"traj_ids": ids},
            "next": {"done": torch.tensor(done).bool()[..., None]},
        },
        ids.shape,
    )
    if worker is not None:
        rows = torch.tensor(worker)[:, None, None].expand(*ids.shape, 1)
        batch.set(("next", WORKER_KEY), rows.clone())
    return batch


def test_renumbering_separates_rows_that_share_a_collector_id():
    # Two Ray actors: each numbers its episodes from 0, so both rows say 0 then 1.
    batch = _steps([[0, 0, 1, 1], [0, 0, 1, 1]], [[0, 1, 0, 1], [0, 1, 0, 1]])
    assert renumber_trajectories(batch, first=0) == 4
    assert batch.get(TRAJ_KEY).tolist() == [[0, 0, 1, 1], [2, 2, 3, 3]]


def test_renumbering_cuts_after_done_and_continues_from_first():
    batch = _steps([[5, 5, 5, 5]], [[0, 1, 0, 0]])  # a reset the ids did not show
    assert renumber_trajectories(batch, first=10) == 12
    assert batch.get(TRAJ_KEY).tolist() == [[10, 10, 11, 11]]
    flat = _steps([[3, 3, 4]], [[0, 0, 1]]).reshape(-1)  # one env, batch [T]
    assert renumber_trajectories(flat, first=0) == 2
    assert flat.get(TRAJ_KEY).tolist() == [0, 0, 1]


def test_renumbering_keeps_batched_env_rows_apart():
    # [workers, envs, T]: four rows, every one its own trajectory.
    ids = [[[0, 0], [1, 1]], [[2, 2], [3, 3]]]
    batch = TensorDict(
        {"collector": {"traj_ids": torch.tensor(ids)}, "next": {"done": torch.ones(2, 2, 2, 1)}},
        [2, 2, 2],
    )
    batch.set(("next", "done"), torch.tensor([[[0, 1]] * 2] * 2).bool()[..., None])
    assert renumber_trajectories(batch, first=1) == 5
    assert batch.get(TRAJ_KEY).reshape(-1).tolist() == [1, 1, 2, 2, 3, 3, 4, 4]


def test_worker_episode_counts_count_done_steps_by_worker():
    batch = _steps([[0, 0, 1, 1], [2, 2, 2, 2]], [[0, 1, 0, 1], [0, 0, 0, 1]], worker=[1, 0])
    assert worker_episode_counts(batch) == {0: 1, 1: 2}


def test_stored_sequences_never_cross_a_worker_boundary(tmp_path):
    """Two workers whose episodes carry the same collector ids, stored side by side: every
    sampled sequence comes from one worker's one episode."""
    steps = 8
    replay = ReplayConfig(capacity=1000, batch_sequences=16, sequence_length=4, memmap=False)
    buffer = build_replay_buffer(replay, None)
    store = ["action", ("next", "done"), TRAJ_KEY, ("next", WORKER_KEY)]
    settings = LoopSettings(
        updates_per_batch=0, seed_episodes=1, episodes_per_batch=2, sequences=16, grad_clip=1.0
    )
    trainer = Trainer(
        collector=[],
        buffer=buffer,
        model=torch.nn.Linear(1, 1),
        loss=torch.nn.Identity(),
        optimizer=torch.optim.SGD(torch.nn.Linear(1, 1).parameters(), lr=0.1),
        loggers=[],
        settings=settings,
        state=TrainState(),
        store_keys=store,
    )
    for batch_index in range(3):
        batch = _steps([[0] * steps, [0] * steps], [[0] * (steps - 1) + [1]] * 2, worker=[0, 1])
        batch.set("action", torch.arange(2 * steps).float().reshape(2, steps, 1) + batch_index)
        batch.set(("next", "reward"), torch.zeros(2, steps, 1))
        trainer.store(batch, seconds=1.0)
    assert trainer.state.trajectories == 6
    assert trainer.state.worker_episodes == {"0": 3, "1": 3}
    for _ in range(20):
        sample = buffer.sample().reshape(16, 4)
        workers = sample.get(("next", WORKER_KEY))
        ids = sample.get(TRAJ_KEY)
        assert (workers == workers[:, :1]).all()
        assert (ids == ids[:, :1]).all()
        actions = sample.get("action")[..., 0]
        assert (actions[:, 1:] - actions[:, :-1] == 1).all()  # consecutive steps of one row


# --- the workers' environments -------------------------------------------------------------


def test_worker_envs_stamp_record_and_name_their_episodes(tmp_path):
    agent = build_agent(DEBUG)
    record = RecorderConfig(folder=str(tmp_path), observation_keys=("observation",))
    env_config = dataclasses.replace(DEBUG.env, max_episode_steps=5)
    recipe = WorkerEnvs(
        env_config,
        agent.policy.make_tensordict_primer(),
        seed=3,
        worker=1,
        envs=2,
        record=record,
        run=RunInfo("run"),
        start_index=4,
    )
    env = recipe()
    assert env.batch_size == torch.Size([2])
    rollout = env.rollout(5, break_when_any_done=False)
    env.close()
    assert (rollout.get(("next", WORKER_KEY)) == 1).all()
    first = rollout.get("observation")[:, 0]
    assert not torch.equal(first[0], first[1])  # seeds 3 and 4
    files = sorted(p.name for p in (tmp_path / "run").iterdir())
    assert files == [f"{worker_prefix(1)}_000004.mcap", f"{worker_prefix(1)}_000005.mcap"]
    assert read_episode(tmp_path / "run" / files[0]).shape == torch.Size([5])


def test_worker_stamp_adds_a_spec_entry():
    env = TransformedEnv(make_env(EnvConfig("pendulum", max_episode_steps=2)), WorkerStamp(3))
    assert env.observation_spec[WORKER_KEY].dtype == torch.int64
    assert env.reset().get(WORKER_KEY).tolist() == [3]


# --- the collectors, end to end ------------------------------------------------------------


@pytest.mark.parametrize("collector", ["multisync", "multiasync", "ray"])
def test_two_workers_train_checkpoint_and_resume(tmp_path, collector):
    config = _multi(collector)
    run = tmp_path / "run"
    trainer = train(config, run)
    per_batch = config.collect.episodes_per_iteration
    assert trainer.state.episodes == 2 * per_batch
    assert trainer.state.trajectories == 2 * per_batch
    counts = trainer.state.worker_episodes
    assert sum(counts.values()) == 2 * per_batch
    if collector == "multisync":
        assert counts == {"0": 2, "1": 2}
        # The planning time comes with the workers' steps (the learner's policy plans none).
        # Only here is a batch planned: asynchronous workers each start at random.
        planned = (run / "logs" / "scalars" / "collect" / "planning_ms.csv").read_text().split()
        assert planned and all(float(line.split(",")[1]) > 0 for line in planned)
    # A file written after the last checkpoint (by a worker of a killed run) goes aside.
    folder = run / "episodes" / "run"
    stale = folder / f"{worker_prefix(0)}_{counts.get('0', 0):06d}.mcap"
    stale.write_bytes(b"not an episode of the checkpoint")
    longer = dataclasses.replace(
        config, collect=dataclasses.replace(config.collect, total_episodes=3 * per_batch)
    )
    resumed = train(longer, run, resume=True)
    assert resumed.state.episodes == 3 * per_batch
    assert resumed.state.trajectories == 3 * per_batch
    assert stale.with_name(stale.name + ".after-checkpoint").exists()
    for worker, count in resumed.state.worker_episodes.items():
        names = sorted(p.name for p in folder.glob(f"{worker_prefix(int(worker))}_*.mcap"))
        stored = [f"{worker_prefix(int(worker))}_{i:06d}.mcap" for i in range(count)]
        # An asynchronous worker runs ahead: the episode it was collecting when the learner
        # had enough is logged too (a whole episode, after those the buffer holds). How far
        # is timing: one episode on 2 cores; with both workers on one core a worker was
        # seen 2 ahead (a CI run pinned to one core), so the bound is 2, not 1.
        assert names[:count] == stored
        assert len(names) - count <= (0 if collector == "multisync" else 2)
    ids = resumed.buffer.storage[:].get(TRAJ_KEY)
    changes = int((ids[1:] != ids[:-1]).sum()) + 1
    assert changes == 3 * per_batch == len(set(ids.tolist()))  # unique over the run
    saved = json.loads((run / "state.json").read_text())["worker_episodes"]
    assert saved == resumed.state.worker_episodes


def test_a_resumed_multi_worker_run_plans_with_its_checkpoints_weights(tmp_path, monkeypatch):
    config = _multi("multisync")
    run = tmp_path / "run"
    trained = train(config, run).model  # the weights of the final checkpoint
    collected = []
    store = Trainer.store

    def keep(self, batch, seconds):
        collected.append(batch.reshape(-1).clone())
        return store(self, batch, seconds)

    monkeypatch.setattr(Trainer, "store", keep)
    per_batch = config.collect.episodes_per_iteration
    longer = dataclasses.replace(
        config, collect=dataclasses.replace(config.collect, total_episodes=3 * per_batch)
    )
    train(longer, run, resume=True)  # the final checkpoint owes no update: no sync after one
    first = collected[0]  # planned by the workers before this session's first update
    assert torch.allclose(first.get(("next", "belief")), _next_beliefs(trained, first), atol=1e-5)


def test_a_resume_that_lays_out_its_envs_otherwise_is_refused(tmp_path):
    config = _multi("multisync")
    run = tmp_path / "run"
    train(config, run)
    per_batch = config.collect.episodes_per_iteration
    for changes, named in [
        (dict(envs_per_worker=2, episodes_per_iteration=4), "collect.envs_per_worker=1 (now 2)"),
        (dict(collector="single", workers=1, episodes_per_iteration=1), "collect.collector="),
    ]:
        changes.setdefault("total_episodes", 4 * per_batch)
        other = dataclasses.replace(config, collect=dataclasses.replace(config.collect, **changes))
        with pytest.raises(ValueError, match=rf"was collected with .*{re.escape(named)}"):
            train(other, run, resume=True)
    fewer = dataclasses.replace(config, eval=dataclasses.replace(config.eval, episodes=2))
    with pytest.raises(ValueError, match=r"eval\.episodes=1 \(now 2\)"):
        train(fewer, run, resume=True)


def _next_beliefs(model, batch: TensorDict) -> torch.Tensor:
    """What ``model`` predicts for the recorded steps: the belief after each action."""
    with torch.no_grad():
        belief = batch.get("belief")
        started = batch.get("is_init")
        belief = torch.where(started, model.initial_belief(batch.batch_size), belief)
        observation = model.preprocess(batch.get(model.config.observation_key))
        state, _ = model.posterior(belief, model.encode(observation))
        return model.transition(state, belief, batch.get("action"))[2]


@pytest.mark.parametrize("collector", ["multisync", "multiasync", "ray"])
def test_workers_plan_with_the_weights_sent_after_an_update(collector):
    config = _multi(collector, total_episodes=40)
    config = dataclasses.replace(
        config, collect=dataclasses.replace(config.collect, seed_episodes=1)
    )
    agent = build_agent(config)
    plan = CollectionPlan(episodes=40, random=0, steps=config.env.max_episode_steps)
    primer = agent.policy.make_tensordict_primer()
    record = dataclasses.replace(config.record, enabled=False)
    envs = [
        WorkerEnvs(config.env, primer, seed=w, worker=w, envs=1, record=record, run=RunInfo("r"))
        for w in range(2)
    ]
    collector_ = build_collector(config, plan, agent.policy, envs, device="cpu")
    try:
        batches = iter(collector_)
        before = next(batches).reshape(-1)
        old = [p.detach().clone() for p in agent.model.parameters()]
        assert torch.allclose(
            before.get(("next", "belief")), _next_beliefs(agent.model, before), atol=1e-5
        )
        with torch.no_grad():
            for parameter in agent.model.parameters():
                parameter.add_(0.05 * torch.randn_like(parameter))
        collector_.update_policy_weights_()
        # Synchronous: the very next batch. Asynchronous: each worker may have one batch
        # under way with the old weights; the one after it has the new ones.
        tries = 1 if collector == "multisync" else 3
        for _ in range(tries):
            after = next(batches).reshape(-1)
            predicted = _next_beliefs(agent.model, after)
            if torch.allclose(after.get(("next", "belief")), predicted, atol=1e-5):
                break
        else:
            pytest.fail(
                f"no batch of the {tries} after the update was planned with the new weights"
            )
        with torch.no_grad():
            for parameter, value in zip(agent.model.parameters(), old, strict=True):
                parameter.copy_(value)
        assert not torch.allclose(
            after.get(("next", "belief")), _next_beliefs(agent.model, after), atol=1e-3
        )
    finally:
        collector_.shutdown()


def test_one_process_plans_for_two_envs_in_one_call(tmp_path):
    config = dataclasses.replace(
        DEBUG,
        collect=dataclasses.replace(
            DEBUG.collect, envs_per_worker=2, episodes_per_iteration=2, total_episodes=4
        ),
    )
    trainer = train(config, tmp_path / "run")
    assert trainer.state.episodes == 4 and trainer.state.trajectories == 4
    ids = trainer.buffer.storage[:].get(TRAJ_KEY)
    assert int((ids[1:] != ids[:-1]).sum()) + 1 == 4
    names = sorted(p.name for p in (tmp_path / "run" / "episodes" / "run").glob("episode_*"))
    assert names == [f"episode_{i:06d}.mcap" for i in range(4)]
    episode = read_episode(tmp_path / "run" / "episodes" / "run" / names[2])
    assert episode.shape == torch.Size([DEBUG.env.max_episode_steps])


def test_the_envs_of_neighbouring_seeds_replay_no_episode_of_each_other():
    # With ``seed + i``, seed 0's second env was seed 1's first: a two-seed study with two
    # envs each shared half its episodes.
    starts = {}
    for seed in (0, 1):
        env = batched_env(DEBUG.env, seed, render=False, envs=2)
        try:
            observation = env.reset().get("observation")
        finally:
            env.close()
        starts[seed] = [observation[i] for i in range(2)]
    single = make_env(dataclasses.replace(DEBUG.env, seed=1)).reset().get("observation")
    torch.testing.assert_close(starts[1][0], single)  # the first env keeps the run's seed
    firsts = [first for pair in starts.values() for first in pair]
    for i, a in enumerate(firsts):
        for b in firsts[i + 1 :]:
            assert not torch.equal(a, b)


def test_total_episodes_must_fill_whole_batches():
    collect = dataclasses.replace(
        DEBUG.collect, collector="multisync", workers=2, episodes_per_iteration=2, total_episodes=5
    )
    with pytest.raises(ValueError, match=r"total_episodes \(5\) must be a multiple of"):
        dataclasses.replace(DEBUG, collect=collect)


def test_ray_refuses_to_render_and_says_what_to_use():
    pixels = dataclasses.replace(DEBUG.env, from_pixels=True)
    collect = dataclasses.replace(DEBUG.collect, collector="ray", workers=2)
    with pytest.raises(ValueError, match=r"cannot render .* Use --collector multisync"):
        dataclasses.replace(DEBUG, env=pixels, collect=collect)
    frames = dataclasses.replace(DEBUG.record, enabled=True, render_frames=True)
    with pytest.raises(ValueError, match="EGL context"):
        dataclasses.replace(DEBUG, record=frames, collect=collect)


def test_a_workers_random_actions_follow_the_runs_seed():
    # TorchRL seeds a worker process only in set_seed (which would reseed its envs too):
    # without its own seeding, each run's seed episodes, noise and samples differed.
    from torchrl.collectors import MultiSyncCollector

    agent = build_agent(DEBUG)
    env_config = dataclasses.replace(DEBUG.env, max_episode_steps=4)
    record = RecorderConfig(enabled=False)

    def actions(start_index: int) -> torch.Tensor:
        recipe = WorkerEnvs(
            env_config,
            agent.policy.make_tensordict_primer(),
            seed=3,
            worker=0,
            envs=1,
            record=record,
            run=RunInfo("run"),
            start_index=start_index,
        )
        collector = MultiSyncCollector(
            [recipe], None, frames_per_batch=4, total_frames=4, init_random_frames=4
        )
        try:
            return torch.cat([batch["action"].reshape(-1) for batch in collector])
        finally:
            collector.shutdown()

    first = actions(0)
    assert torch.equal(actions(0), first)  # the same run again
    assert not torch.equal(actions(4), first)  # a resumed worker goes on with its own stream


class _Constant(torch.nn.Module):
    """Acts 0.5 whatever it observes: its batches tell themselves from random ones."""

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return torch.full((*observation.shape[:-1], 1), 0.5)


@pytest.mark.parametrize(("random", "expected"), [(3, 3), (1, 2)])
def test_asynchronous_workers_act_at_random_for_the_seed_episodes_asked(random, expected):
    # TorchRL starts every asynchronous worker at random while its frame count is short
    # of init_random_frames: R random batches asked of W workers gave R + W - 1.
    from tensordict.nn import TensorDictModule

    config = _multi("multiasync", total_episodes=6)
    plan = CollectionPlan(episodes=6, random=random, steps=config.env.max_episode_steps)
    record = dataclasses.replace(config.record, enabled=False)
    primer = build_agent(config).policy.make_tensordict_primer()
    envs = [
        WorkerEnvs(config.env, primer, seed=w, worker=w, envs=1, record=record, run=RunInfo("r"))
        for w in range(2)
    ]
    policy = TensorDictModule(_Constant(), in_keys=["observation"], out_keys=["action"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore" if random >= 2 else "error")
        if random < 2:
            with pytest.raises(UserWarning, match="each worker's first batch is random"):
                build_collector(config, plan, policy, envs, device="cpu")
            warnings.simplefilter("ignore")
        collector_ = build_collector(config, plan, policy, envs, device="cpu")
    try:
        kinds = [bool((batch["action"] == 0.5).all()) for batch in collector_]
    finally:
        collector_.shutdown()
    assert len(kinds) == 6 and kinds.count(False) == expected


def test_the_policy_reports_its_mean_planning_time_since_the_last_look(monkeypatch):
    # Two numbers, not a list of every call: a worker's copy, never asked, must not grow.
    from gradcem_torchrl.world_model import policy as policy_module

    agent = build_agent(DEBUG)
    env = make_env(DEBUG.env)
    env.append_transform(agent.policy.make_tensordict_primer())
    ticks = iter([10.0, 10.002, 20.0, 20.004])  # calls of 2 ms and 4 ms
    monkeypatch.setattr(policy_module.time, "perf_counter", lambda: next(ticks))
    state = env.reset()
    for _ in range(2):
        state = env.step(agent.policy(state))["next"]
    assert agent.policy.pop_planning_ms() == pytest.approx(3.0)
    assert math.isnan(agent.policy.pop_planning_ms())  # nothing since


def test_a_batch_carries_the_planning_time_of_its_planned_steps_only(monkeypatch):
    from gradcem_torchrl.world_model import policy as policy_module

    agent = build_agent(DEBUG)
    env = make_env(DEBUG.env)
    env.append_transform(agent.policy.make_tensordict_primer())
    ticks = iter([10.0, 10.002])  # one call of 2 ms
    monkeypatch.setattr(policy_module.time, "perf_counter", lambda: next(ticks))
    planned = agent.policy(env.reset())
    assert planned["planning_ms"].shape == () and planned["planning_ms"] == pytest.approx(2.0)
    # A worker collector's random seed steps hold the zeros its buffers were laid out with.
    batch = torch.stack([planned.select("planning_ms"), planned.select("planning_ms") * 0])
    assert agent.policy.batch_planning_ms(batch) == pytest.approx(2.0)
    assert math.isnan(agent.policy.batch_planning_ms(batch[1:]))
    assert math.isnan(agent.policy.batch_planning_ms(planned.exclude("planning_ms")))


@pytest.mark.parametrize(
    ("random", "workers", "frames_per_actor", "warns"),
    [(5, 2, 3, True), (4, 2, 2, False), (5, 4, 2, True)],
)
def test_ray_actors_each_take_an_equal_share_of_the_random_batches_and_say_when_it_is_more(
    random, workers, frames_per_actor, warns
):
    # TorchRL gives each Ray actor init_random_frames // W and rounds up to whole batches
    # per actor: 5 seed episodes on 2 actors were 6, without a word.
    from gradcem_torchrl.training.collection import _init_random_frames

    config = _multi("ray", workers=workers, total_episodes=8)
    steps = config.env.max_episode_steps
    plan = CollectionPlan(episodes=8, random=random, steps=steps)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        frames = _init_random_frames(config.collect, plan)
    per_actor = frames // workers
    assert -(-per_actor // steps) == frames_per_actor  # whole batches an actor acts at random
    said = [str(w.message) for w in caught if "Ray actors" in str(w.message)]
    assert bool(said) == warns
    if warns:
        assert f"so {frames_per_actor * workers} will be" in said[0]


def test_planning_time_waits_for_the_device_before_and_after_the_planner(monkeypatch):
    # CUDA runs kernels asynchronously: without a sync the clock read the launch time only.
    from gradcem_torchrl.training import evaluation
    from gradcem_torchrl.world_model import policy as policy_module

    events: list[str] = []
    agent = build_agent(DEBUG)
    planner = agent.policy.planner
    real_forward = type(planner).forward
    monkeypatch.setattr(
        type(planner),
        "forward",
        lambda self, td: events.append("plan") or real_forward(self, td),
    )
    for module in (policy_module, evaluation):
        monkeypatch.setattr(
            module, "synchronize", lambda device: events.append(f"sync {torch.device(device)}")
        )
    env = make_env(DEBUG.env)
    env.append_transform(agent.policy.make_tensordict_primer())
    agent.policy(env.reset())
    device = f"sync {agent.model.device}"
    assert events == [device, "plan", device]
    events.clear()
    evaluation.TimedPolicy(agent.policy)(env.reset())
    assert events == [device, device, "plan", device, device]  # the timed call, the planner's


def test_evaluate_warns_for_the_seed_of_any_env_the_run_collected_from(capsys):
    # Only the run's seed and its evaluation seed were checked: worker 1's seed, or the
    # second env of a batch, replayed collected start states without a word.
    from gradcem_torchrl.training.builders import env_seed
    from gradcem_torchrl.training.collection import WORKER_SEED_STRIDE, collection_seeds
    from gradcem_torchrl.training.run import EVAL_SEED_OFFSET
    from pipelines.evaluate import _warn_seen_start_states

    config = dataclasses.replace(_multi("multisync", workers=2, envs=2), seed=7)
    seeds = collection_seeds(config)
    assert seeds == [env_seed(7 + w * WORKER_SEED_STRIDE, i) for w in (0, 1) for i in (0, 1)]
    assert len(set(seeds)) == 4
    for seed in [*seeds, 7 + EVAL_SEED_OFFSET]:
        _warn_seen_start_states(seed, config)
        assert f"--seed {seed} is the seed of the episodes the run" in capsys.readouterr().err
    _warn_seen_start_states(12345, config)
    assert capsys.readouterr().err == ""


def test_in_a_batched_env_only_the_env_whose_episode_ended_starts_its_belief_afresh():
    # Two pendulums of episodes 3 and 5 steps, collected together: at each step each row's
    # belief is its own previous next-belief, except where that row's episode began, and
    # every next-belief is the filter of the action the env executed (noise included).
    import functools

    from torchrl.collectors import Collector
    from torchrl.envs import SerialEnv

    from gradcem_torchrl import CEMPlanner
    from gradcem_torchrl.world_model import (
        LatentImaginationEnv,
        PlaNetPolicy,
        PlaNetWorldModel,
        WorldModelConfig,
    )

    torch.manual_seed(0)
    makers = [
        functools.partial(make_env, EnvConfig("pendulum", max_episode_steps=n, seed=i))
        for i, n in enumerate((3, 5))
    ]
    env = TransformedEnv(SerialEnv(2, makers))
    config = WorldModelConfig("vector", observation_dim=3, action_dim=1, belief_size=16)
    model = PlaNetWorldModel(dataclasses.replace(config, state_size=6, hidden_size=24))
    planner = CEMPlanner(LatentImaginationEnv(model, env.action_spec[0]), 4, 2, 8, 2)
    policy = PlaNetPolicy(model, planner, exploration_noise=0.3)
    env.append_transform(policy.make_tensordict_primer())
    collector = Collector(env, policy, frames_per_batch=20, total_frames=20)
    batch = next(iter(collector))  # [2, 10]
    collector.shutdown()
    init = batch["is_init"].squeeze(-1)
    assert init[0].nonzero().flatten().tolist() == [0, 3, 6, 9]
    assert init[1].nonzero().flatten().tolist() == [0, 5]
    for row in range(2):
        for step in range(1, batch.shape[1]):
            if not init[row, step]:  # carried: the row's own belief, not reset with the other
                assert torch.equal(
                    batch["belief"][row, step], batch["next", "belief"][row, step - 1]
                )
    with torch.no_grad():
        belief = torch.where(batch["is_init"], model.initial_belief(batch.shape), batch["belief"])
        state, _ = model.posterior(belief, model.encode(model.preprocess(batch["observation"])))
        expected = model.transition(state, belief, batch["action"])[2]
    torch.testing.assert_close(batch["next", "belief"], expected, rtol=0, atol=1e-6)
