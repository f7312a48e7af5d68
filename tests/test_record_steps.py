"""Recording step by step (the pipelines' path, :class:`RecordSteps`) writes exactly what
recording the same steps as a batch writes, and still refuses steps out of TorchRL's layout."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_mcap_logging import RUN, assert_bit_equal, make_steps
from torchrl.envs import InitTracker, SerialEnv, TransformedEnv

from gradcem_torchrl.benchmarks.mcap import SceneEnv
from gradcem_torchrl.logging import (
    CollectorRecorder,
    RecorderConfig,
    RecordSteps,
    read_episode,
    read_episode_log,
)
from gradcem_torchrl.logging.scan import scan_file
from gradcem_torchrl.logging.step_buffer import equal_arrays as _equal


def _recorder(folder, **kwargs) -> CollectorRecorder:
    config = RecorderConfig(folder=str(folder), observation_keys=("position",), **kwargs)
    return CollectorRecorder(config, RUN)


def test_a_step_with_its_next_given_apart_writes_what_a_batch_writes(tmp_path):
    steps = make_steps(7)  # NaN, -0.0, inf, subnormals: only a bit-exact log keeps them
    with _recorder(tmp_path / "batch") as batch:
        batch.record(steps)
    with _recorder(tmp_path / "merged") as merged:
        for step in steps.unbind(0):
            merged.record_step(step)
    with _recorder(tmp_path / "apart", flush_every=2) as apart:
        for step in steps.unbind(0):
            closed = apart.record_step(step.exclude("next"), step.get("next"))
    assert closed == apart.closed  # the done step closed the file
    expected = read_episode(batch.closed[0])
    assert_bit_equal(expected, steps.select(*expected.keys(True, True)))
    for recorder in (merged, apart):
        (path,) = recorder.closed
        assert_bit_equal(read_episode(path), expected)


def test_a_step_out_of_layout_is_refused_step_by_step(tmp_path):
    steps = make_steps(4)
    first, second = steps[0], steps[1].clone()
    second["position"] = second["position"] + 1.0  # no longer ("next", "position") of step 0
    with _recorder(tmp_path) as recorder:
        recorder.record_step(first.exclude("next"), first.get("next"))
        with pytest.raises(ValueError, match="TorchRL's layout"):
            recorder.record_step(second.exclude("next"), second.get("next"))


def test_steps_given_one_at_a_time_are_copied_and_reach_the_file_at_each_flush(tmp_path):
    steps = make_steps(12)
    # An env that reuses its output tensors in place (shared buffers): a recorder that kept
    # views instead of copies would log the last step twelve times.
    reused = steps[0].clone()
    with _recorder(tmp_path, flush_every=5) as recorder:
        for t, step in enumerate(steps.unbind(0)):
            reused.update_(step)
            recorder.record_step(reused.exclude("next"), reused.get("next"))
            if t < 11:
                (writer,) = recorder.open_episodes.values()
                assert writer.steps == t + 1  # the buffered steps count, and their rewards
                rewards = steps["next", "reward"][: t + 1].double().sum().item()
                assert writer.episode_return == pytest.approx(rewards, rel=1e-12)
                chunks = scan_file(writer.part_path).chunks
                assert chunks == (t + 1) // 5, t  # on disk at steps 5 and 10, not before
    (path,) = recorder.closed
    logged = read_episode(path)
    assert_bit_equal(logged, steps.select(*logged.keys(True, True)))


def test_a_step_of_another_shape_is_refused_and_the_steps_before_it_are_kept(tmp_path):
    steps = make_steps(4)
    wider = steps[3].clone().exclude("action")
    wider["action"] = torch.zeros(steps["action"].shape[-1] + 1)
    refused = r"step 3: \('action',\) has shape \(3,\)"
    with pytest.raises(ValueError, match=refused), _recorder(tmp_path) as recorder:
        for step in [*steps[:3].unbind(0), wider]:
            recorder.record_step(step.exclude("next"), step.get("next"))
    (part,) = tmp_path.rglob("*.mcap.part")  # aborted: the three steps before are on disk
    log = read_episode_log(part)
    assert log.steps == 3 and log.end["clean_close"] is False
    assert_bit_equal(read_episode(part), steps[:3].select(*read_episode(part).keys(True, True)))


def test_equal_is_exact_with_nan_equal_to_nan():
    nan = np.array([np.nan, 1.0, -0.0])
    assert _equal(nan, nan.copy())
    assert _equal(np.array([0.0]), np.array([-0.0]))  # equal values, other bits
    assert not _equal(nan, np.array([np.nan, 1.0, 1e-300]))
    assert not _equal(np.zeros(3), np.zeros(4))
    assert not _equal(np.zeros((2, 2), np.uint8), np.ones((2, 2), np.uint8))
    assert _equal(np.arange(3, dtype=np.int64), np.arange(3, dtype=np.int32))


@pytest.mark.parametrize("envs", [1, 2])
def test_record_steps_in_an_env_writes_what_its_rollout_holds(tmp_path, envs):
    def make() -> SceneEnv:
        return SceneEnv("tracking", max_steps=6)

    base = make() if envs == 1 else SerialEnv(envs, make)
    config = RecorderConfig(folder=str(tmp_path), observation_keys=("observation",))
    with CollectorRecorder(config, RUN) as recorder:
        env = TransformedEnv(base, InitTracker())
        env.append_transform(RecordSteps(recorder))
        torch.manual_seed(0)
        rollout = env.rollout(6, break_when_any_done=False)  # [*envs, 6]: one episode each
    assert len(recorder.closed) == envs
    rows = rollout.reshape(-1, 6)
    for row, path in zip(rows.unbind(0), sorted(recorder.closed), strict=True):
        logged = read_episode(path)
        assert_bit_equal(logged, row.select(*logged.keys(True, True)))
    env.close()
