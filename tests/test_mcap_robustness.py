"""Episode logs stay right when their inputs change: seed and planned episodes in one buffer,
episodes of other entries side by side, refused steps, resets without ``done``, dtypes."""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
import warnings
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from test_mcap_logging import DIAGNOSTICS, RUN, assert_bit_equal, make_steps, write_episode
from torchrl.envs import SerialEnv, TransformedEnv
from torchrl.envs.utils import step_mdp

from gradcem_torchrl.envs import PointMassEnv
from gradcem_torchrl.logging import (
    CollectorRecorder,
    EpisodeFormatError,
    EpisodeWriter,
    LeftOutEntriesWarning,
    RecorderConfig,
    RecordSteps,
    SkippedEpisodesWarning,
    TruncatedEpisodeWarning,
    convert_to_buffer,
    episodes_to_replay_buffer,
    load_replay_buffer,
    plot_episode,
    read_episode,
    read_episode_log,
    summarize,
)
from gradcem_torchrl.logging.reader import data_entries

LENGTHS = [4, 6, 5, 7, 3]


def _run_folder(folder: Path, seed_first: bool) -> list[TensorDict]:
    """A run's episodes as the training records them: 2 seed episodes (random actions, no
    planner diagnostics) and 3 planned ones, seed ones first or last."""
    planned = [False, False, True, True, True] if seed_first else [True, True, True, False, False]
    episodes = []
    with CollectorRecorder(RecorderConfig(folder=str(folder)), RUN) as recorder:
        for index, (length, plans) in enumerate(zip(LENGTHS, planned, strict=True)):
            steps = make_steps(length, seed=index, episode=float(index))
            episodes.append(steps if plans else steps.exclude("planner"))
            assert len(recorder.record(episodes[-1])) == 1
    return episodes


@pytest.mark.parametrize("seed_first", [True, False], ids=["seed_first", "planned_first"])
def test_replay_convert_keeps_what_seed_and_planned_episodes_share(tmp_path, capsys, seed_first):
    from pipelines import replay

    episodes = _run_folder(tmp_path / "episodes", seed_first)
    out = tmp_path / "buffer"
    assert replay.main(["convert", str(tmp_path / "episodes"), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    for name in DIAGNOSTICS:
        assert f"('planner', '{name}') (in 3 of 5)" in printed
    data = load_replay_buffer(out)[:]
    assert len(data) == sum(LENGTHS) and "planner" not in data
    expected = torch.cat([e.exclude("planner") for e in episodes])
    assert_bit_equal(data.exclude("collector", "index"), expected)
    assert set(data.exclude("collector", "index").keys(True, True)) == set(
        expected.keys(True, True)
    )
    traj = data["collector", "traj_ids"]
    assert torch.equal(traj, torch.repeat_interleave(torch.arange(5), torch.tensor(LENGTHS)))
    manifest = json.loads((out / "episodes.json").read_text())
    assert manifest["left_out"] == [{"entry": ["planner", k], "episodes": 3} for k in DIAGNOSTICS]
    assert ["action"] in manifest["entries"] and ["planner", "return"] not in manifest["entries"]


def test_the_library_warns_of_the_entries_it_leaves_out(tmp_path):
    for index, plans in enumerate([False, True]):
        steps = make_steps(3, seed=index)
        write_episode(
            tmp_path / "logs" / f"e{index}.mcap", steps if plans else steps.exclude("planner")
        )
    with pytest.warns(LeftOutEntriesWarning, match=r"\('planner', 'return'\) \(in 1 of 2\)"):
        buffer = episodes_to_replay_buffer(tmp_path / "logs", tmp_path / "buffer")
    assert len(buffer) == 6 and "planner" not in buffer[:]
    with warnings.catch_warnings():  # episodes that share every entry: nothing to say
        warnings.simplefilter("error")
        convert_to_buffer(tmp_path / "logs" / "e1.mcap", tmp_path / "one")
    assert "planner" in load_replay_buffer(tmp_path / "one")[:]


@pytest.mark.parametrize(
    ("change", "message"),
    [("dtype", "float32 of shape [2], but float64"), ("shape", "float64 of shape [3], but")],
)
def test_a_shared_entry_of_another_shape_or_dtype_is_named_with_its_file(tmp_path, change, message):
    steps = make_steps(3)
    first = write_episode(tmp_path / "logs" / "e0.mcap", steps)
    other = steps.clone()
    if change == "dtype":
        other["action"] = other["action"].float()
    else:
        other["action"] = torch.rand(3, 3, dtype=torch.float64)
    odd = write_episode(tmp_path / "logs" / "e1.mcap", other)
    with pytest.raises(
        EpisodeFormatError, match=re.escape(f"entry ('action',) is {message}")
    ) as error:
        convert_to_buffer(tmp_path / "logs", tmp_path / "buffer")
    assert error.value.path == odd and str(first) in str(error.value)
    assert not (tmp_path / "buffer" / "episodes.json").exists()


def _truncated(path: Path, keep: float) -> Path:
    """A copy of ``path`` without footer (its writer crashed), as ``.mcap.part``."""
    part = path.with_name(path.name.replace(".mcap", "_crashed.mcap.part"))
    raw = path.read_bytes()
    part.write_bytes(raw[: int(len(raw) * keep)])
    return part


def test_entries_from_the_summary_are_those_the_reader_gives(tmp_path):
    steps = make_steps(12)
    steps["planner", "return"] = steps["planner", "return"].bfloat16()
    files = [
        write_episode(tmp_path / "a.mcap", steps, config=RecorderConfig(flush_every=3)),
        write_episode(tmp_path / "b.mcap", steps.exclude(("next", "done"))),  # done is made
    ]
    chw = steps.clone()
    chw["pixels"], chw["next", "pixels"] = (
        p.permute(0, 3, 1, 2) for p in (chw["pixels"], chw["next", "pixels"])
    )
    files.append(write_episode(tmp_path / "c.mcap", chw))
    for file in files:
        [fast], [full] = summarize(file), summarize(file, check=True)
        assert fast.entries == full.entries == data_entries(read_episode(file)), file
    assert fast.entries[("pixels",)] == ((3, 8, 8), "uint8")
    [crashed] = summarize(_truncated(files[0], 0.6))  # read fully: no footer
    assert crashed.status == "truncated" and 0 < crashed.steps < 12
    assert crashed.entries == summarize(files[0])[0].entries
    shutil.move(files[1], tmp_path / "elsewhere.mcap.bak")
    shutil.move(files[2], tmp_path / "elsewhere2.mcap.bak")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TruncatedEpisodeWarning)
        warnings.simplefilter("error", LeftOutEntriesWarning)
        data = load_replay_buffer(
            convert_to_buffer(tmp_path, tmp_path / "rb", include_partial=True)
        )[:]
    assert len(data) == 12 + crashed.steps and data["planner", "return"].dtype == torch.bfloat16


def _rows_step(obs: float, done: list[bool], planner: bool, mask: list[bool] | None = None):
    """One step of two environments, batch ``[2, 1]`` (what RecordSteps hands over)."""
    root = torch.tensor([[[obs]], [[obs + 10]]])
    data = {
        "obs": root,
        "action": root * 2,
        "next": {"obs": root + 1, "reward": root * 3, "done": torch.tensor(done).view(2, 1, 1)},
    }
    if planner:
        data["planner"] = {"return": root[..., 0] * 5}
    if mask is not None:
        data["collector"] = {"mask": torch.tensor(mask).view(2, 1)}
    return TensorDict(data, [2, 1])


def test_an_episode_starting_beside_an_open_one_records_its_own_entries(tmp_path):
    with CollectorRecorder(RecorderConfig(folder=str(tmp_path)), RUN) as recorder:
        recorder.record(_rows_step(0.0, [True, False], planner=False))  # the seed steps
        # Planned from here on: row 0 starts an episode, row 1 continues its own.
        recorder.record(_rows_step(1.0, [False, False], planner=True))
        recorder.record(_rows_step(2.0, [True, True], planner=True))
    seed, planned, continued = (read_episode_log(p) for p in recorder.closed)
    assert [seed.steps, continued.steps, planned.steps] == [1, 3, 2]
    assert "/planner" not in seed.topics and "/planner" not in continued.topics
    assert planned.data["planner", "return"].tolist() == [5.0, 10.0]  # every planned step
    assert continued.data["obs"].flatten().tolist() == [10.0, 11.0, 12.0]
    assert planned.start["traj_id"] == 0 and continued.start["traj_id"] == 1


def test_a_new_episode_without_the_entries_of_an_open_one_records_without_them(tmp_path):
    with CollectorRecorder(RecorderConfig(folder=str(tmp_path)), RUN) as recorder:
        recorder.record(_rows_step(0.0, [True, False], planner=True, mask=[True, True]))
        # Row 1 has no step in this batch (padding); row 0 starts an episode without planner.
        step = _rows_step(1.0, [True, False], planner=False, mask=[True, False])
        (closed,) = recorder.record(step)
    new = read_episode_log(closed)
    assert new.steps == 1 and "/planner" not in new.topics
    (open_one,) = recorder.closed[2:]  # row 1's, closed by the recorder
    assert "/planner" in read_episode_log(open_one).topics


def test_an_open_episode_that_loses_an_entry_is_refused_before_anything_is_written(tmp_path):
    recorder = CollectorRecorder(RecorderConfig(folder=str(tmp_path)), RUN)
    recorder.record(_rows_step(0.0, [True, False], planner=True))
    (open_one,) = recorder.open_episodes.values()
    step = _rows_step(1.0, [False, False], planner=False)  # row 1's episode had diagnostics
    with pytest.raises(KeyError, match=rf"{open_one.path}.*no \('planner', 'return'\)"):
        recorder.record(step)
    assert open_one.steps == 1 and len(list(tmp_path.rglob("*.mcap*"))) == 2  # no new file
    recorder.end_rows([1])  # the row's episode ends there; the batch then fits
    assert len(recorder.record(step)) == 0 and len(recorder.open_episodes) == 2
    recorder.close()
    assert [read_episode_log(p).steps for p in recorder.closed] == [1, 1, 1, 1]


def _steps(a: int, b: int, action: int = 1) -> TensorDict:
    """Steps ``a..b-1`` of an episode whose observation is the step index."""
    obs = torch.arange(12.0).reshape(12, 1)
    return TensorDict(
        {
            "obs": obs[a:b],
            "action": torch.zeros(b - a, action),
            "next": {"obs": obs[a + 1 : b + 1], "reward": torch.ones(b - a, 1)},
        },
        [b - a],
    )


def test_a_refused_batch_leaves_the_episode_where_it_was(tmp_path):
    writer = EpisodeWriter(tmp_path / "e.mcap", run=RUN)
    writer.write(_steps(0, 3))
    with pytest.raises(
        ValueError, match=r"steps 3\.\.4: \('action',\) has shape \(2,\); .* \(1,\)"
    ):
        writer.write(_steps(3, 5, action=2))
    with pytest.raises(ValueError, match="TorchRL's layout"):
        writer.write(_steps(5, 8))  # steps 3 and 4 never reached the file
    writer.write(_steps(3, 5))
    for step in _steps(5, 7).unbind(0):
        writer.write(step)
    bad = _steps(7, 8)[0]
    bad["action"] = bad["action"].double()
    with pytest.raises(ValueError, match=r"step 7: \('action',\) has dtype float64; .* float32"):
        writer.write(bad)
    with pytest.raises(ValueError, match="TorchRL's layout"):
        writer.write(_steps(8, 9)[0])
    writer.write(_steps(7, 8)[0])
    writer.close()
    data = read_episode(writer.path)
    assert data["obs"].flatten().tolist() == list(range(8))
    assert data["next", "obs"].flatten().tolist() == list(range(1, 9))


@pytest.mark.parametrize("batched", [False, True], ids=["step", "batch"])
def test_another_dtype_is_refused_not_cast_and_the_steps_before_are_kept(tmp_path, batched):
    steps = _steps(0, 3)
    steps["action"] = torch.tensor([[1], [2], [3]], dtype=torch.uint8)
    changed = steps[1:].clone() if batched else steps[1].clone()
    changed["action"] = torch.full_like(changed["action"], 300, dtype=torch.int64)
    writer = EpisodeWriter(tmp_path / "e.mcap", run=RUN)
    writer.write(steps[:1] if batched else steps[0])
    message = rf"{writer.path}, steps? 1.*\('action',\) has dtype int64; .* uint8"
    with pytest.raises(ValueError, match=message):
        writer.write(changed)
    for part in [steps[1:]] if batched else steps[1:].unbind(0):
        writer.write(part)
    writer.close()
    assert read_episode(writer.path)["action"].flatten().tolist() == [1, 2, 3]


def test_a_step_missing_an_entry_is_named(tmp_path):
    steps = make_steps(3)
    with CollectorRecorder(RecorderConfig(folder=str(tmp_path)), RUN) as recorder:
        recorder.record_step(steps[0])
        (writer,) = recorder.open_episodes.values()
        with pytest.raises(KeyError, match=rf"{writer.path}: the step has no \('next', 'done'\)"):
            recorder.record_step(steps[1].exclude(("next", "done")))
        with pytest.raises(KeyError, match=r"no \('planner', 'return'\)"):
            writer.write(steps[1].exclude(("planner", "return")))
        for step in steps[1:].unbind(0):
            recorder.record_step(step)
    logged = read_episode(recorder.closed[0])
    assert_bit_equal(logged, steps.select(*logged.keys(True, True)))


@pytest.mark.parametrize("batched", [False, True], ids=["step", "batch"])
def test_bfloat16_entries_round_trip_bit_exactly(tmp_path, batched):
    steps = make_steps(6)
    steps["next", "reward"][0] = 0.5  # finite: the return is compared below
    for key in (
        "action",
        ("planner", "return"),
        ("next", "reward"),
        "position",
        ("next", "position"),
    ):
        steps[key] = steps[key].bfloat16()
    with EpisodeWriter(tmp_path / "e.mcap", run=RUN) as writer:
        for part in [steps] if batched else steps.unbind(0):
            writer.write(part)
        expected_return = steps["next", "reward"].double().sum().item()
        assert writer.episode_return == expected_return
    logged = read_episode(writer.path)
    assert logged["action"].dtype == torch.bfloat16
    for key in steps.keys(True, True):
        expected = (
            steps[key] if steps[key].dtype != torch.bfloat16 else steps[key].view(torch.int16)
        )
        value = (
            logged[key] if logged[key].dtype != torch.bfloat16 else logged[key].view(torch.int16)
        )
        assert torch.equal(value, expected), key
    assert read_episode_log(writer.path).end["return"] == expected_return


def test_unsupported_dtypes_and_shape_changes_name_the_entry(tmp_path):
    steps = _steps(0, 3)
    steps["action"] = steps["action"].to(torch.complex64)
    with pytest.raises(
        TypeError, match=r"cannot log \('action',\) of dtype torch.complex64: .*bfloat16"
    ):
        EpisodeWriter(tmp_path / "a.mcap", run=RUN).write(steps)
    with pytest.raises(
        ValueError, match=r"\('obs',\) has shape \(2,\); the episode's steps have \(1,\)"
    ):
        writer = EpisodeWriter(tmp_path / "b.mcap", run=RUN)
        writer.write(_steps(0, 2))
        wide = _steps(2, 4)
        wide["obs"], wide["next", "obs"] = (
            wide["obs"].repeat(1, 2),
            wide["next", "obs"].repeat(1, 2),
        )
        writer.write(wide)


def test_a_reset_ends_the_episode_and_the_next_step_opens_another(tmp_path):
    config = RecorderConfig(folder=str(tmp_path), observation_keys=("position",))
    with CollectorRecorder(config, RUN) as recorder:
        env = TransformedEnv(PointMassEnv.single_obstacle(dims=2, horizon=5), RecordSteps(recorder))
        torch.manual_seed(0)
        rollouts = [env.rollout(3), env.rollout(3), env.rollout(7, break_when_any_done=False)]
    logs = [read_episode_log(p) for p in recorder.closed]
    assert [log.steps for log in logs] == [3, 3, 5, 2]
    assert [log.end["done"] for log in logs] == [False, False, True, False]
    assert all(log.end["clean_close"] for log in logs)
    parts = [rollouts[0], rollouts[1], rollouts[2][:5], rollouts[2][5:]]
    for log, part in zip(logs, parts, strict=True):
        assert_bit_equal(log.data, part.select(*log.data.keys(True, True)))


def test_a_partial_reset_ends_only_the_episodes_of_the_rows_it_resets(tmp_path):
    config = RecorderConfig(folder=str(tmp_path), observation_keys=("position",))
    with CollectorRecorder(config, RUN) as recorder:
        base = SerialEnv(2, lambda: PointMassEnv.single_obstacle(dims=2, horizon=9))
        env = TransformedEnv(base, RecordSteps(recorder))
        torch.manual_seed(0)
        first = env.rollout(2)
        state = step_mdp(first[:, -1])  # where both rows are; reset row 0 only
        state["_reset"] = torch.tensor([[True], [False]])
        state = env.reset(state)
        assert [p.name for p in recorder.closed] == ["episode_000000.mcap"]  # row 0's
        second = env.rollout(3, auto_reset=False, tensordict=state)
    env.close()
    by_row = {read_episode_log(p).start["traj_id"]: [] for p in recorder.closed}
    for path in recorder.closed:
        by_row[read_episode_log(path).start["traj_id"]].append(read_episode(path))
    assert [len(e) for e in by_row[0]] == [2, 3] and [len(e) for e in by_row[1]] == [5]
    expected = {0: [first[0], second[0]], 1: [torch.cat([first[1], second[1]])]}
    for row, episodes in by_row.items():
        for logged, part in zip(episodes, expected[row], strict=True):
            assert_bit_equal(logged, part.select(*logged.keys(True, True)))


def _crashed_before_a_flush(tmp_path: Path) -> Path:
    """A ``.part`` file as a writer killed before its first flush leaves it: no step."""
    writer = EpisodeWriter(tmp_path / "run" / "episode_000000.mcap", run=RUN)
    for step in make_steps(4).unbind(0):
        writer.write(step)  # buffered until the flush at step 50
    crashed = tmp_path / "crashed" / "episode_000000.mcap.part"
    crashed.parent.mkdir()
    shutil.copy(writer.part_path, crashed)
    writer.close()
    return crashed


def test_viewing_an_episode_without_steps_names_the_file(tmp_path, capsys):
    from pipelines import replay

    crashed = _crashed_before_a_flush(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TruncatedEpisodeWarning)
        for command in ("plot", "view"):
            out = tmp_path / f"{command}.png"
            assert replay.main([command, str(crashed.parent), "--out", str(out)]) == 1
            err = capsys.readouterr().err
            assert err.startswith(f"error: {crashed}: no complete step") and not out.exists()
        with pytest.raises(ValueError, match="no complete step"):
            plot_episode(crashed)
    good = tmp_path / "run" / "episode_000000.mcap"
    with pytest.raises(KeyError) as error:
        plot_episode(good, action_key="steer")
    assert error.value.args[0].startswith(
        f"{good}: no actions under 'steer'; entries: ('action',),"
    )
    assert replay.main(["view", str(good), "--out", str(tmp_path / "v.png"), "--key", "x"]) == 1
    assert capsys.readouterr().err.startswith(
        f"error: {good}: no frames under 'x' (a state-based run logs camera frames with "
        "record.render_frames=True: train --record-frames); entries: "
    )


def _folder_with_bad_files(folder: Path) -> tuple[list[TensorDict], list[Path]]:
    """Three good episodes, an empty one (opened and closed without a step), a damaged
    copy of a good one (a byte of its data changed) and a file that is not MCAP."""
    good = [make_steps(length, seed=i) for i, length in enumerate(LENGTHS[:3])]
    paths = [write_episode(folder / f"episode_{i:06d}.mcap", s) for i, s in enumerate(good)]
    with EpisodeWriter(folder / "episode_000003.mcap", run=RUN):
        pass
    raw = bytearray(paths[1].read_bytes())
    raw[len(raw) // 3] ^= 0xFF
    damaged = folder / "episode_000004.mcap"
    damaged.write_bytes(bytes(raw))
    invalid = folder / "episode_000005.mcap"
    invalid.write_bytes(b"not an episode")
    return good, [damaged, invalid]


def test_a_conversion_names_every_unreadable_file_or_skips_them_when_asked(tmp_path, capsys):
    from pipelines import replay

    good, bad = _folder_with_bad_files(tmp_path / "logs")
    out = tmp_path / "buffer"
    with pytest.raises(EpisodeFormatError) as error:
        convert_to_buffer(tmp_path / "logs", out)
    assert "2 of its 6 episode files cannot be read" in str(error.value)
    assert all(str(path) in str(error.value) for path in bad)
    assert not (out / "episodes.json").exists()
    assert replay.main(["convert", str(tmp_path / "logs"), "--out", str(out)]) == 1
    assert "--skip-damaged" in capsys.readouterr().err
    assert (
        replay.main(["convert", str(tmp_path / "logs"), "--out", str(out), "--skip-damaged"]) == 0
    )
    assert "note: left out 2 of its 6 episode files" in capsys.readouterr().out
    manifest = json.loads((out / "episodes.json").read_text())
    assert [Path(s["file"]) for s in manifest["skipped"]] == [path.resolve() for path in bad]
    assert len(manifest["sources"]) == 6 and len(manifest["episodes"]) == 3
    stored = load_replay_buffer(out)[:]
    assert len(stored) == sum(len(steps) for steps in good)
    for index, steps in enumerate(good):
        rows = stored[stored["collector", "traj_ids"] == index]
        assert_bit_equal(rows.select(*steps.keys(True, True)), steps)


def test_a_refused_overwrite_keeps_the_earlier_conversion(tmp_path):
    good, bad = _folder_with_bad_files(tmp_path / "logs")
    with pytest.warns(SkippedEpisodesWarning, match="left out 2 of its 6 episode files"):
        out = convert_to_buffer(tmp_path / "logs", tmp_path / "buffer", skip_damaged=True)
    before = sorted(p.relative_to(out) for p in out.rglob("*"))
    with pytest.raises(EpisodeFormatError, match="cannot be read"):
        convert_to_buffer(tmp_path / "logs", out, overwrite=True)  # without skip_damaged
    assert sorted(p.relative_to(out) for p in out.rglob("*")) == before
    assert len(load_replay_buffer(out)) == sum(len(steps) for steps in good)
    # Nothing left to convert once the unreadable files are skipped: said so.
    with pytest.raises(EpisodeFormatError, match="1 of its 1 episode files cannot be read"):
        convert_to_buffer(bad[0], tmp_path / "other", skip_damaged=True)


def test_an_overwrite_refused_for_another_layout_keeps_the_earlier_conversion(tmp_path):
    logs = tmp_path / "logs"
    for i in range(2):
        write_episode(logs / f"episode_00000{i}.mcap", make_steps(3, seed=i))
    out = convert_to_buffer(logs, tmp_path / "buffer")
    before = sorted(p.relative_to(out) for p in out.rglob("*"))
    wider = make_steps(3, seed=2)
    wider["position"] = torch.zeros(3, 5)  # another observation size
    wider["next", "position"] = torch.zeros(3, 5)
    write_episode(logs / "episode_000002.mcap", wider)
    with pytest.raises(EpisodeFormatError, match="one buffer cannot hold both"):
        convert_to_buffer(logs, out, overwrite=True)
    assert sorted(p.relative_to(out) for p in out.rglob("*")) == before
    assert len(load_replay_buffer(out)) == 6


def test_a_conversion_is_reused_from_another_working_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for i in range(2):
        write_episode(Path("logs") / f"episode_00000{i}.mcap", make_steps(3, seed=i))
    first = episodes_to_replay_buffer("logs", "buffer")  # relative paths
    (tmp_path / "sub").mkdir()
    monkeypatch.chdir(tmp_path / "sub")
    again = episodes_to_replay_buffer(tmp_path / "logs", tmp_path / "buffer")
    assert len(again) == len(first) == 6
    assert_bit_equal(again[:], first[:])


def test_a_damaged_conversion_is_refused_before_it_is_mapped_and_left_as_it_is(tmp_path):
    # A short storage file (an interrupted copy of a run folder) used to load as zeros, and
    # loading filled the file back to its size with them.
    write_episode(tmp_path / "logs" / "episode_000000.mcap", make_steps(10, seed=0))
    episodes_to_replay_buffer(tmp_path / "logs", tmp_path / "buffer")
    storage = tmp_path / "buffer" / "storage"
    cut = max(storage.rglob("*.memmap"), key=lambda path: path.stat().st_size)
    size = cut.stat().st_size
    cut.write_bytes(cut.read_bytes()[: size // 2])
    for load in (
        lambda: load_replay_buffer(tmp_path / "buffer"),
        lambda: episodes_to_replay_buffer(tmp_path / "logs", tmp_path / "buffer"),
    ):
        with pytest.raises(EpisodeFormatError, match=rf"{re.escape(cut.name)}: holds {size // 2}"):
            load()
    assert cut.stat().st_size == size // 2
    cut.unlink()
    with pytest.raises(EpisodeFormatError, match="missing from the converted buffer"):
        load_replay_buffer(tmp_path / "buffer")


def test_a_conversion_of_files_collected_again_under_the_same_names_is_refused(tmp_path):
    logs = tmp_path / "logs"
    write_episode(logs / "episode_000000.mcap", make_steps(10, seed=0))
    episodes_to_replay_buffer(logs, tmp_path / "buffer")
    # The same file copied (a new modification time, the same bytes) is the same episode.
    copy = tmp_path / "copy"
    copy.mkdir()
    shutil.copy(logs / "episode_000000.mcap", copy / "episode_000000.mcap")
    (logs / "episode_000000.mcap").unlink()
    shutil.move(copy / "episode_000000.mcap", logs / "episode_000000.mcap")
    assert len(episodes_to_replay_buffer(logs, tmp_path / "buffer")) == 10
    # Another episode under that name (a run collected again) is not.
    (logs / "episode_000000.mcap").unlink()
    write_episode(logs / "episode_000000.mcap", make_steps(30, seed=1))
    with pytest.raises(ValueError, match=r"have changed since .* --overwrite"):
        episodes_to_replay_buffer(logs, tmp_path / "buffer")
    # The same size, another modification time and other bytes: the hash tells them apart
    # (the manifest made to record another file of this size).
    (logs / "episode_000000.mcap").unlink()
    write_episode(logs / "episode_000000.mcap", make_steps(10, seed=0))
    episodes_to_replay_buffer(logs, tmp_path / "fresh")
    manifest = tmp_path / "fresh" / "episodes.json"
    document = json.loads(manifest.read_text())
    document["source_files"][0].update(mtime_ns=0, sha256="0" * 64)
    manifest.write_text(json.dumps(document))
    with pytest.raises(ValueError, match=r"have changed since"):
        episodes_to_replay_buffer(logs, tmp_path / "fresh")


def test_an_overwrite_stopped_while_writing_keeps_the_earlier_conversion(tmp_path, monkeypatch):
    # The earlier conversion used to be deleted before the files were read a second time:
    # a kill, a full disk or a refusal there left no buffer at all.
    from gradcem_torchrl.logging import buffer as buffer_module

    logs, out = tmp_path / "logs", tmp_path / "buffer"
    write_episode(logs / "episode_000000.mcap", make_steps(6, seed=0))
    convert_to_buffer(logs, out)
    first = load_replay_buffer(out)[:]
    write_episode(logs / "episode_000001.mcap", make_steps(4, seed=1))

    def killed(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(buffer_module, "_extend", killed)
    with pytest.raises(KeyboardInterrupt):
        convert_to_buffer(logs, out, overwrite=True)
    assert_bit_equal(load_replay_buffer(out)[:], first)  # the earlier one, whole
    monkeypatch.undo()
    # A file gone between the two reads (a live episode renamed from .part as it ended).
    real = buffer_module.read_episode_log

    def gone(path):
        if path.name == "episode_000001.mcap":
            raise FileNotFoundError(path)
        return real(path)

    monkeypatch.setattr(buffer_module, "read_episode_log", gone)
    with pytest.raises(EpisodeFormatError, match="moved or deleted while it was being conv"):
        convert_to_buffer(logs, out, overwrite=True)
    assert sorted(p.name for p in out.iterdir()) == ["episodes.json", "storage"]  # no staging
    assert_bit_equal(load_replay_buffer(out)[:], first)
    monkeypatch.undo()
    assert len(load_replay_buffer(convert_to_buffer(logs, out, overwrite=True))) == 10
    assert sorted(p.name for p in out.iterdir()) == ["episodes.json", "storage"]


@pytest.mark.parametrize("killed_after", ["manifest unlinked", "storage moved in"])
def test_a_swap_killed_midway_is_finished_by_the_next_load(tmp_path, killed_after):
    logs, out, other = tmp_path / "logs", tmp_path / "buffer", tmp_path / "other"
    write_episode(logs / "episode_000000.mcap", make_steps(6, seed=0))
    convert_to_buffer(logs, out)
    write_episode(logs / "episode_000001.mcap", make_steps(4, seed=1))
    convert_to_buffer(logs, other)  # the new conversion, as staged
    new = load_replay_buffer(other)[:]
    staging = out / ".staging"
    staging.mkdir()
    (out / "episodes.json").unlink()  # the swap's first step
    if killed_after == "storage moved in":
        shutil.rmtree(out / "storage")
        (other / "storage").rename(out / "storage")
    else:
        (other / "storage").rename(staging / "storage")
    (other / "episodes.json").rename(staging / "episodes.json")
    for _ in range(2):  # finished once, then a plain load
        assert_bit_equal(load_replay_buffer(out)[:], new)
    assert sorted(p.name for p in out.iterdir()) == ["episodes.json", "storage"]
    assert len(episodes_to_replay_buffer(logs, out)) == 10  # offline --resume reuses it


def test_a_part_file_written_on_between_the_two_reads_is_cut_to_its_summary(tmp_path, monkeypatch):
    from gradcem_torchrl.logging import buffer as buffer_module

    logs = tmp_path / "logs"
    write_episode(logs / "episode_000000.mcap", make_steps(6, seed=0))
    live = write_episode(logs / "episode_000001.mcap", make_steps(5, seed=1))
    live = live.rename(live.with_name(live.name + ".part"))
    real = buffer_module.read_episode_log

    def grown(path):  # the live run flushed three more steps after the summary
        log = real(path)
        if path == live:
            log = dataclasses.replace(log, data=torch.cat([log.data, log.data[:3]]))
        return log

    monkeypatch.setattr(buffer_module, "read_episode_log", grown)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TruncatedEpisodeWarning)
        out = convert_to_buffer(logs, tmp_path / "buffer", include_partial=True)
    stored = load_replay_buffer(out)[:]
    assert len(stored) == 11
    assert torch.equal(stored[6:]["action"], real(live).data["action"])


def test_a_conversion_of_logs_moved_elsewhere_is_reused_and_one_of_others_is_not(tmp_path):
    logs = tmp_path / "run-a" / "episodes"
    for i in range(2):
        write_episode(logs / f"episode_00000{i}.mcap", make_steps(5, seed=i))
    first = episodes_to_replay_buffer(logs, tmp_path / "buffer")[:]
    moved = tmp_path / "run-b"
    (tmp_path / "run-a").rename(moved)  # a run folder renamed: same files, other paths
    assert_bit_equal(episodes_to_replay_buffer(moved / "episodes", tmp_path / "buffer")[:], first)
    # Recorded where they are now: the next resume reads no file to know them.
    manifest = json.loads((tmp_path / "buffer" / "episodes.json").read_text())
    assert all("run-b" in source for source in manifest["sources"])
    assert all("run-b" in episode["file"] for episode in manifest["episodes"])
    from gradcem_torchrl.logging import buffer_files

    def unread(path):
        raise AssertionError(f"{path} was read")

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(buffer_files, "sha256", unread)
        assert len(episodes_to_replay_buffer(moved / "episodes", tmp_path / "buffer")) == 10
    (moved / "episodes" / "episode_000001.mcap").unlink()
    write_episode(moved / "episodes" / "episode_000001.mcap", make_steps(5, seed=7))
    with pytest.raises(ValueError, match="episode files that have changed since"):
        episodes_to_replay_buffer(moved / "episodes", tmp_path / "buffer")
    (moved / "episodes").rename(tmp_path / "again")  # moved, and one of them another episode
    with pytest.raises(ValueError, match="other episode files than those under"):
        episodes_to_replay_buffer(tmp_path / "again", tmp_path / "buffer")


def test_a_conversions_storage_is_on_the_disk_before_its_manifest_is_written(tmp_path, monkeypatch):
    import os

    from gradcem_torchrl.logging import buffer as buffer_module
    from gradcem_torchrl.logging import buffer_files

    events = []
    real_fsync, real_write = os.fsync, buffer_module.write_atomic

    def fsync(descriptor):
        events.append(("sync", os.readlink(f"/proc/self/fd/{descriptor}")))
        return real_fsync(descriptor)

    def write(path, data):
        events.append(("write", str(path)))
        return real_write(path, data)

    monkeypatch.setattr(buffer_files.os, "fsync", fsync)
    monkeypatch.setattr(buffer_module, "write_atomic", write)
    write_episode(tmp_path / "logs" / "episode_000000.mcap", make_steps(5, seed=0))
    out = convert_to_buffer(tmp_path / "logs", tmp_path / "buffer")
    manifest = next(i for i, (kind, path) in enumerate(events) if kind == "write")
    synced = {Path(path).name for kind, path in events[:manifest] if kind == "sync"}
    stored = {path.name for path in (out / "storage").rglob("*.memmap")}
    assert stored and stored <= synced


def test_a_conversion_goes_on_where_the_file_system_cannot_sync_a_folder(tmp_path, monkeypatch):
    import errno
    import os
    import stat

    from gradcem_torchrl.logging import buffer_files

    real = os.fsync

    def fsync(descriptor):
        if stat.S_ISDIR(os.fstat(descriptor).st_mode):  # some network and FUSE mounts
            raise OSError(errno.EINVAL, "Invalid argument")
        return real(descriptor)

    monkeypatch.setattr(buffer_files.os, "fsync", fsync)
    write_episode(tmp_path / "logs" / "episode_000000.mcap", make_steps(5, seed=0))
    assert len(load_replay_buffer(convert_to_buffer(tmp_path / "logs", tmp_path / "b"))) == 5


def test_moved_logs_of_several_runs_are_recorded_file_by_file_where_they_are_now(tmp_path):
    # The same names in every run's folder: each file follows its own contents.
    logs = tmp_path / "logs"
    for run, seed in (("run-a", 0), ("run-b", 5)):
        for i in range(2):
            write_episode(
                logs / run / "episodes" / f"episode_00000{i}.mcap", make_steps(4, seed + i)
            )
    first = episodes_to_replay_buffer(logs, tmp_path / "buffer")[:]
    logs.rename(tmp_path / "moved")
    assert_bit_equal(episodes_to_replay_buffer(tmp_path / "moved", tmp_path / "buffer")[:], first)
    manifest = json.loads((tmp_path / "buffer" / "episodes.json").read_text())
    files = [Path(episode["file"]) for episode in manifest["episodes"]]
    assert all(path.exists() and "moved" in path.parts for path in files)
    rows = [(episode["row"], episode["steps"]) for episode in manifest["episodes"]]
    for (row, steps), path in zip(rows, files, strict=True):  # each episode's own steps
        assert torch.equal(first["action"][row : row + steps], read_episode(path)["action"])


def test_a_conversion_of_a_folder_with_an_empty_episode_is_reused(tmp_path):
    good, bad = _folder_with_bad_files(tmp_path / "logs")
    for path in bad:
        path.unlink()
    first = episodes_to_replay_buffer(tmp_path / "logs", tmp_path / "buffer")
    again = episodes_to_replay_buffer(tmp_path / "logs", tmp_path / "buffer")  # no refusal
    assert len(first) == len(again) == sum(len(steps) for steps in good)
    # A conversion that took the .part files too is reused with them.
    part = write_episode(tmp_path / "logs" / "episode_000009.mcap", make_steps(2))
    part.rename(part.with_name(part.name + ".part"))
    convert_to_buffer(tmp_path / "logs", tmp_path / "all", include_partial=True)
    assert len(episodes_to_replay_buffer(tmp_path / "logs", tmp_path / "all")) == len(first) + 2


def _plain_steps(n: int) -> TensorDict:
    """``n`` steps with no done flag (so no flush at the episode's end)."""
    obs = torch.randn(n + 1, 2)
    return TensorDict(
        {
            "obs": obs[:-1],
            "action": torch.randn(n, 1),
            "next": {"obs": obs[1:], "reward": torch.randn(n, 1)},
        },
        [n],
    )


def _records(data: bytes) -> list[tuple[int, int]]:
    """(offset, opcode) of the records of an MCAP file, to its footer."""
    import struct

    pos, records = 8, []
    while pos + 9 <= len(data):
        opcode, length = struct.unpack_from("<BQ", data, pos)
        records.append((pos, opcode))
        pos += 9 + length
        if opcode == 0x0F:  # the footer
            break
    return records


def _write_plain(path: Path, n: int, *, end_record_first: bool = False) -> Path:
    writer = EpisodeWriter(path, run=RUN, config=RecorderConfig(flush_every=5))
    for step in _plain_steps(n).unbind(0):
        writer.write(step)
    if end_record_first:  # the order of earlier versions: end record, then the last chunk
        writer._writer.flush = lambda: None
    return writer.close()


def test_an_episode_file_writes_its_last_chunk_before_its_end_record(tmp_path):
    # A crash once the end record is written has then lost no step.
    records = _records(_write_plain(tmp_path / "e.mcap", 12).read_bytes())
    end = max(offset for offset, opcode in records if opcode == 0x0C)  # metadata
    assert max(offset for offset, opcode in records if opcode == 0x06) < end  # chunks


def test_a_file_cut_after_an_end_record_written_before_its_last_chunk_is_truncated(tmp_path):
    # Earlier versions wrote the end record first: cut in the last chunk, such a file lost
    # steps its end record counts. It is read as truncated, not refused as damaged.
    path = _write_plain(tmp_path / "e.mcap", 12, end_record_first=True)
    data = path.read_bytes()
    records = _records(data)
    end = max(offset for offset, opcode in records if opcode == 0x0C)
    last_chunk = min(offset for offset, opcode in records if opcode == 0x06 and offset > end)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: last_chunk + 20])
    with pytest.warns(TruncatedEpisodeWarning, match="recovered 10 complete steps"):
        assert read_episode_log(cut).steps == 10


def test_unchecked_crcs_let_no_bare_protobuf_error_out(tmp_path):
    # validate_crcs=False lets a flipped byte reach the message decoder: a file's error
    # (EpisodeLogError naming it), never protobuf's own DecodeError.
    from gradcem_torchrl.logging.errors import EpisodeLogError

    with EpisodeWriter(
        tmp_path / "e.mcap", run=RUN, config=RecorderConfig(compression="none")
    ) as writer:
        writer.write(_plain_steps(4))
    data = writer.path.read_bytes()
    flipped = tmp_path / "flipped.mcap"
    errors = set()
    for offset in range(len(data) // 4, len(data) // 2):  # the messages
        damaged = bytearray(data)
        damaged[offset] ^= 0xFF
        flipped.write_bytes(damaged)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                read_episode_log(flipped, validate_crcs=False)
        except EpisodeLogError as error:
            errors.add(type(error).__name__)
    assert "EpisodeFormatError" in errors  # some flips break a message's payload
