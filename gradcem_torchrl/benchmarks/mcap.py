"""The parts of the MCAP log benchmark (``pipelines/bench_mcap.py``): a synthetic rendered
scene, a rendering environment, a stand-in planning load, and the timed write, read and
collection-overhead runs.

Episodes hold 64×64 RGB frames of a synthetic scene (:class:`SceneRenderer`: a panning
``tracking`` camera or a fixed ``static`` one), a 5-D observation, a 1-D action, reward, done
flags and planner diagnostics (a 12-step plan, its return, 5 iterations).
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase, InitTracker, TransformedEnv

from gradcem_torchrl.logging import (
    CollectorRecorder,
    EpisodeWriter,
    RecorderConfig,
    RunInfo,
    read_episode,
)
from gradcem_torchrl.logging.transform import RecordSteps
from gradcem_torchrl.planners import SearchConfig, optimize_sequences

SCENES = ("tracking", "static")
HORIZON, ITERATIONS, OBS, ACT = 12, 5, 5, 1


class SceneRenderer:
    """64×64 frames of a rendered-looking scene: a shaded sky with a fixed noise texture, a
    checkered floor, and an orange cart-and-pole moving smoothly.

    ``scene="tracking"``: the camera follows the agent, so the textured sky and the floor
    move by a fraction of a pixel every frame (like dm_control's walker or cheetah, whose
    64×64 renders take 2.9 and 1.4 KB per frame in zstd chunks). ``scene="static"``: a fixed
    camera (like cartpole-swingup, 0.36 KB per frame).
    """

    def __init__(self, size: int = 64, scene: str = "tracking", seed: int = 0) -> None:
        if scene not in SCENES:
            raise ValueError(f"scene must be one of {SCENES}, got {scene!r}")
        rng = np.random.default_rng(seed)
        self.size, self.scroll = size, scene == "tracking"
        self.y, self.x = np.mgrid[0:size, 0:size].astype(np.float32)
        self.texture = rng.normal(0, 6, size=(size, 4 * size)).astype(np.float32)
        y = self.y[..., None] / size
        self.sky = np.concatenate([30 + 40 * y, 60 + 50 * y, 110 + 60 * y], -1)
        self.horizon = int(size * 0.7)

    def __call__(self, t: int) -> np.ndarray:
        size, x, y, horizon = self.size, self.x, self.y, self.horizon
        # The camera pans 0.7 pixel per frame: the sky texture is resampled, as in a render.
        shift = 0.7 * t if self.scroll else 0.0
        start, frac = int(shift) % (3 * size), shift - int(shift)
        texture = self.texture[:, start : start + size + 1]
        img = self.sky + ((1 - frac) * texture[:, :-1] + frac * texture[:, 1:])[..., None]
        depth = y[horizon:] - horizon + 1
        u = (x[horizon:] - size / 2) / depth * 8 + shift
        check = ((np.floor(u / 4) + np.floor(40.0 / depth)) % 2)[..., None]
        img[horizon:] = np.array([40, 70, 110]) + check * np.array([30, 30, 40])
        cx, cy, angle = size / 2 + 12 * np.sin(t * 0.05), horizon - 6, np.pi * np.sin(t * 0.03)
        px, py = cx + 20 * np.sin(angle), cy - 20 * np.cos(angle)
        dist = np.abs((py - cy) * x - (px - cx) * y + px * cy - py * cx) / 20
        along = ((x - cx) * (px - cx) + (y - cy) * (py - cy)) / 400
        agent = ((x - cx) ** 2 + (y - cy) ** 2 < 16) | ((dist < 1.2) & (along > 0) & (along < 1))
        img[agent] = (230, 150, 70)
        return np.clip(img, 0, 255).astype(np.uint8)


def render_scene(steps: int, scene: str = "tracking", seed: int = 0) -> np.ndarray:
    """``[steps, 64, 64, 3]`` uint8 frames of :class:`SceneRenderer`."""
    renderer = SceneRenderer(scene=scene, seed=seed)
    return np.stack([renderer(t) for t in range(steps)])


def make_episode(steps: int, scene: str = "tracking", seed: int = 0) -> TensorDict:
    """A ``[steps]`` episode in TorchRL layout, with planner diagnostics."""
    gen = torch.Generator().manual_seed(seed)
    frames = torch.from_numpy(render_scene(steps + 1, scene, seed))
    obs = torch.randn(steps + 1, OBS, generator=gen)
    done = torch.zeros(steps, 1, dtype=torch.bool)
    done[-1] = True
    planner = {
        "action_sequence": torch.rand(steps, HORIZON, ACT, generator=gen) * 2 - 1,
        "return": torch.randn(steps, generator=gen),
        "iteration_best_return": torch.randn(steps, ITERATIONS, generator=gen),
        "iteration_mean_return": torch.randn(steps, ITERATIONS, generator=gen),
    }
    return TensorDict(
        {
            "pixels": frames[:-1],
            "observation": obs[:-1],
            "action": torch.rand(steps, ACT, generator=gen) * 2 - 1,
            "planner": planner,
            "next": {
                "pixels": frames[1:],
                "observation": obs[1:],
                "reward": torch.rand(steps, 1, generator=gen),
                "terminated": torch.zeros(steps, 1, dtype=torch.bool),
                "truncated": done.clone(),
                "done": done,
            },
        },
        batch_size=[steps],
    )


class Timer:
    """Wall-clock and CPU seconds of a block (CPU time: robust to other load on the machine)."""

    def __enter__(self) -> Timer:
        self._wall, self._cpu = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc: object) -> None:
        self.wall = time.perf_counter() - self._wall
        self.cpu = time.process_time() - self._cpu


def _config(folder: Path, compression: str = "zstd") -> RecorderConfig:
    return RecorderConfig(
        folder=str(folder), observation_keys=("observation",), compression=compression
    )


def bench_write(
    episode: TensorDict, folder: Path, episodes: int, batch: int, compression: str = "zstd"
) -> dict:
    """Writes ``episodes`` copies through :class:`CollectorRecorder` in collector batches."""
    run = RunInfo("bench", env="synthetic", planner="cem", seed=0)
    recorder = CollectorRecorder(_config(folder, compression), run)
    steps = episode.batch_size[0]
    batches = [episode[first : first + batch] for first in range(0, steps, batch)]
    with Timer() as timer:
        for _ in range(episodes):
            for data in batches:
                recorder.record(data)
    files = recorder.closed
    size = sum(f.stat().st_size for f in files)
    return {"timer": timer, "steps": steps * episodes, "bytes": size, "files": files}


def bench_step_write(episode: TensorDict, folder: Path, compression: str = "zstd") -> Timer:
    """Writes the episode one step TensorDict at a time (EpisodeWriter.write)."""
    config = _config(folder, compression)
    steps = episode.unbind(0)
    with (
        Timer() as timer,
        EpisodeWriter(folder / "steps.mcap", run=RunInfo("bench"), config=config) as writer,
    ):
        for step in steps:
            writer.write(step)
    return timer


def bench_read(files: list[Path], reference: TensorDict) -> Timer:
    with Timer() as timer:
        for file in files:
            data = read_episode(file)
    if not torch.equal(data["next", "pixels"], reference["next", "pixels"]):
        raise AssertionError("read-back frames differ from the written ones")
    return timer


class SceneEnv(EnvBase):
    """A synthetic pixel environment: 5-D state drifting with the action, rendered frames."""

    def __init__(self, scene: str = "tracking", max_steps: int = 1000) -> None:
        super().__init__(batch_size=())
        self.renderer = SceneRenderer(scene=scene)
        self.max_steps = max_steps
        self.observation_spec = Composite(
            observation=Unbounded((OBS,)),
            pixels=Bounded(0, 255, (64, 64, 3), dtype=torch.uint8),
            t=Unbounded((1,), dtype=torch.int64),
        )
        self.action_spec = Bounded(-1.0, 1.0, (ACT,))
        self.reward_spec = Unbounded((1,))

    def _obs(self, state: torch.Tensor, t: int) -> TensorDict:
        pixels = torch.from_numpy(self.renderer(t))
        return TensorDict(
            {"observation": state, "pixels": pixels, "t": torch.tensor([t])}, batch_size=()
        )

    def _reset(self, tensordict=None, **kwargs) -> TensorDict:
        return self._obs(torch.zeros(OBS), 0)

    def _step(self, tensordict: TensorDict) -> TensorDict:
        t = int(tensordict["t"]) + 1
        state = 0.9 * tensordict["observation"] + 0.1 * tensordict["action"].sum()
        out = self._obs(state, t)
        truncated = torch.tensor([t >= self.max_steps])
        out.update(
            {
                "reward": -(state**2).sum(-1, keepdim=True),
                "done": truncated.clone(),
                "terminated": torch.tensor([False]),
                "truncated": truncated,
            }
        )
        return out

    def _set_seed(self, seed: int | None) -> None:
        torch.manual_seed(seed)


class SimulatedPlanner(nn.Module):
    """CEM over a small MLP model (G=100, K=10, H=12, 5 iterations): the planning cost per
    step of a latent-model MPC agent, on CPU. Returns the action and its diagnostics."""

    def __init__(self) -> None:
        super().__init__()
        self.model = nn.Sequential(nn.Linear(OBS + ACT, 64), nn.Tanh(), nn.Linear(64, OBS + 1))
        self.search = SearchConfig(num_candidates=100, top_k=10, optim_steps=ITERATIONS)

    def objective(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        state = obs.expand(*actions.shape[:-2], OBS)  # [G, OBS]
        total = torch.zeros(actions.shape[:-2])
        for action in actions.unbind(-2):
            out = self.model(torch.cat([state, action], -1))
            state, total = out[..., :OBS], total + out[..., OBS]
        return total

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        mean, std = torch.zeros(HORIZON, ACT), torch.ones(HORIZON, ACT)
        low, high = -torch.ones(ACT), torch.ones(ACT)
        with torch.no_grad():
            plan = optimize_sequences(
                lambda a: self.objective(obs, a),
                mean,
                std,
                self.search,
                method="cem",
                low=low,
                high=high,
            )
        sequence = plan["action_sequence"]
        return (
            sequence[0],
            sequence,
            plan["return"],
            plan["iteration_best_return"],
            plan["iteration_mean_return"],
        )


def _policy() -> TensorDictModule:
    keys = ("action_sequence", "return", "iteration_best_return", "iteration_mean_return")
    return TensorDictModule(
        SimulatedPlanner(),
        in_keys=["observation"],
        out_keys=["action", *[("planner", k) for k in keys]],
    )


class _TimedRecordSteps(RecordSteps):
    """:class:`RecordSteps` adding up the wall-clock seconds spent inside it (the recorder's
    own time per step; ``perf_counter`` costs well under a µs, the CPU clock more)."""

    def __init__(self, recorder: CollectorRecorder) -> None:
        super().__init__(recorder)
        self.seconds = 0.0

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        tick = time.perf_counter()
        out = super()._step(tensordict, next_tensordict)
        self.seconds += time.perf_counter() - tick
        return out


def _collect(
    steps: int,
    scene: str,
    recorder: CollectorRecorder | None,
    batch: int,
    *,
    per_step: bool = False,
) -> tuple[Timer, float]:
    """Times a collection run; returns it and the CPU seconds spent in the recorder.

    ``per_step``: the env records every step as it is made (:class:`RecordSteps`, the
    pipelines' path); otherwise each collector batch is recorded when it comes back. The
    recorder's own time is CPU time for batches, and wall time inside the recording transform
    for steps: reading the CPU clock around every step costs more than recording it on some
    machines (0.8 ms a call measured here).
    """
    torch.manual_seed(0)
    # Two episodes per run, in a transformed env as the pipelines' envs always are (their
    # InitTracker among others): the per-step path costs the recording transform only.
    env = TransformedEnv(SceneEnv(scene, max_steps=max(steps // 2, 1)), InitTracker())
    owned, transform = None, None  # a per-step recorder, closed here at the end
    if per_step and recorder is not None:
        transform = _TimedRecordSteps(recorder)
        env.append_transform(transform)
        recorder, owned = None, recorder
    batch = min(batch, steps)
    collector = Collector(
        env,
        _policy(),
        frames_per_batch=batch,
        total_frames=steps,
        auto_register_policy_transforms=False,
    )
    recording = 0.0
    with Timer() as timer:
        for data in collector:
            if recorder is not None:
                tick = time.process_time()
                recorder.record(data)
                recording += time.process_time() - tick
        if recorder is not None:
            tick = time.process_time()
            recorder.close()
            recording += time.process_time() - tick
        if owned is not None:
            tick = time.perf_counter()
            owned.close()
            recording = transform.seconds + time.perf_counter() - tick
    collector.shutdown()
    return timer, recording


def bench_overhead(
    steps: int, folder: Path, scene: str, repeats: int, batch: int, compression: str = "zstd"
) -> dict:
    """Alternates collection runs without recording, recording each returned batch, and
    recording every step in the env (:class:`RecordSteps`, the pipelines' path), ``repeats``
    each, one torch thread (as a single-environment collector runs). Each overhead is the
    ratio of the medians against the run without recording, in CPU time (robust to other
    processes on the machine) and in wall time; ``recording_share`` is the CPU time inside
    the batch recorder over the rest, ``step_recording_share`` the wall time inside the
    recording transform over the rest (both steadier than the overheads, which carry the
    machine's run-to-run noise)."""
    runs: dict[str, list[Timer]] = {"off": [], "batch": [], "step": []}
    shares: dict[str, list[float]] = {"batch": [], "step": []}
    run = RunInfo("overhead", env="synthetic", planner="cem")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for _ in range(repeats):
            runs["off"].append(_collect(steps, scene, None, batch)[0])
            for path in ("batch", "step"):
                recorder = CollectorRecorder(_config(folder / path, compression), run)
                timer, recording = _collect(steps, scene, recorder, batch, per_step=path == "step")
                runs[path].append(timer)
                total = timer.cpu if path == "batch" else timer.wall
                shares[path].append(recording / (total - recording))
    finally:
        torch.set_num_threads(threads)

    def median(path: str, kind: str) -> float:
        return statistics.median(getattr(t, kind) for t in runs[path])

    result: dict[str, float | int] = {"cpu_off": median("off", "cpu"), "steps": steps}
    for path, prefix in (("batch", ""), ("step", "step_")):
        result[f"{prefix}cpu_on"] = median(path, "cpu")
        result[f"{prefix}overhead_cpu"] = median(path, "cpu") / median("off", "cpu") - 1
        result[f"{prefix}overhead_wall"] = median(path, "wall") / median("off", "wall") - 1
    result["recording_share"] = statistics.median(shares["batch"])
    result["step_recording_share"] = statistics.median(shares["step"])
    return result
