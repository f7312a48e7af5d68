"""Receding-horizon control benchmark: real returns and time per action on a trained model.

Each planner spec is evaluated for N deterministic episodes in the real environment by
``python -m pipelines.evaluate`` in its own one-thread process (``jobs`` at once), so the
figures are what a user gets. Results are cached per spec (``OUT/runs/<slug>.json``): an
interrupted benchmark continues where it stopped. Planning time per action is then
measured once more *in one process*, all specs timed round-robin on the same start latents
against the first spec (the baseline), so that the ratios do not depend on machine load.
The table and figures of the results are :mod:`gradcem_torchrl.benchmarks.control_report`.

A spec is ``NAME[@SETTINGS][:FIELD=VALUE,...]``: a planner name, an optional named setting
(:data:`~gradcem_torchrl.planners.settings.SETTINGS`), and :class:`PlannerConfig` fields,
e.g. ``cem``, ``gradcem@authors``, ``gradcem:num_candidates=60,top_k=6,optimizer=adam,lr=0.03``.
"""

from __future__ import annotations

import itertools
import json
import os
import re
import subprocess
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = [
    "ControlSpec",
    "parse_control_spec",
    "run_episodes",
    "time_specs",
]


@dataclass(frozen=True)
class ControlSpec:
    """One planner configuration of the benchmark, as the evaluate command line takes it."""

    text: str
    """The spec as written, ``NAME[@SETTINGS][:FIELD=VALUE,...]``."""
    planner: str
    settings: str | None
    fields: tuple[tuple[str, str], ...]

    @property
    def slug(self) -> str:
        """A file name for the spec's cached result."""
        return re.sub(r"[^A-Za-z0-9.=_-]+", "_", self.text)

    def cli(self) -> list[str]:
        """The spec as ``pipelines.evaluate`` flags."""
        args = ["--planner", self.planner]
        if self.settings is not None:
            args += ["--settings", self.settings]
        for name, value in self.fields:
            flag = "--" + name.replace("_", "-")
            if value.lower() in ("true", "false"):
                args.append(flag if value.lower() == "true" else "--no-" + flag[2:])
            else:
                args += [flag, value]
        return args

    def planner_config(self, base: Any) -> Any:
        """``base`` (a :class:`PlannerConfig`) with this spec applied, parsed like the CLI."""
        import argparse

        from gradcem_torchrl.planners.settings import add_planner_arguments, planner_from_args

        parser = argparse.ArgumentParser(prog=self.text)
        add_planner_arguments(parser)
        return planner_from_args(base, parser.parse_args(self.cli()))


def parse_control_spec(text: str) -> ControlSpec:
    """Parses ``NAME[@SETTINGS][:FIELD=VALUE,...]``; checks names against the planners' own.

    Examples:
        >>> spec = parse_control_spec("gradcem@authors:num_candidates=60,top_k=6,warm_start=true")
        >>> spec.cli()  # doctest: +NORMALIZE_WHITESPACE
        ['--planner', 'gradcem', '--settings', 'authors', '--num-candidates', '60', '--top-k', '6',
         '--warm-start']
    """
    from gradcem_torchrl.planners.factory import PLANNER_NAMES, PlannerConfig
    from gradcem_torchrl.planners.settings import SETTINGS, WITHOUT_FLAGS, unread_options

    head, _, tail = text.partition(":")
    planner, _, settings = head.partition("@")
    if planner not in PLANNER_NAMES:
        raise ValueError(f"Unknown planner {planner!r} in spec {text!r}: use {PLANNER_NAMES}.")
    if settings and settings not in SETTINGS:
        raise ValueError(f"Unknown settings {settings!r} in spec {text!r}: use {sorted(SETTINGS)}.")
    fields = []
    for item in filter(None, tail.split(",")):
        name, sep, value = item.partition("=")
        if not sep or not value:
            raise ValueError(f"Spec {text!r}: expected FIELD=VALUE, got {item!r}.")
        if name not in PlannerConfig.__dataclass_fields__ or name == "name":
            raise ValueError(f"Spec {text!r}: {name!r} is not a planner field.")
        if name in WITHOUT_FLAGS:
            raise ValueError(
                f"Spec {text!r}: {name!r} cannot be set in a spec (pipelines.evaluate, which "
                "runs it, has no flag for it)."
            )
        fields.append((name, value))
    unread = unread_options([planner], [name for name, _ in fields])
    if unread:
        raise ValueError(f"Spec {text!r}: the {planner} planner does not read {', '.join(unread)}.")
    spec = ControlSpec(text, planner, settings or None, tuple(fields))
    spec.planner_config(PlannerConfig())  # rejects bad values now, not in a worker
    return spec


def run_episodes(
    checkpoint: Path,
    specs: Sequence[ControlSpec],
    out: Path,
    *,
    episodes: int,
    seed: int,
    jobs: int = 2,
    device: str = "cpu",
    on_result: Callable[[ControlSpec, dict[str, Any], bool], None] | None = None,
    resolved: Path | None = None,
) -> dict[str, dict[str, Any]]:
    """Evaluates every spec (``jobs`` one-thread processes at once, the model on
    ``device``); cached results of the same checkpoint (path and content: a run trained on
    since, or another checkpoint copied to the same path, is evaluated again), episodes,
    seed and device are kept. A cached result of other episodes, seed, device or source is
    refused with a ``ValueError`` naming what differs, before anything is evaluated (a quick
    run into a results folder would have replaced its long runs).

    ``on_result(spec, result, cached)`` sees each result as it arrives. A failed evaluation
    raises :class:`RuntimeError` naming the spec and the tail of its output. ``resolved`` is
    the checkpoint ``checkpoint`` stands for, when the caller found it already (to time the
    same one with :func:`time_specs`); by default it is found here.
    """
    from gradcem_torchrl.files import write_atomic
    from gradcem_torchrl.training.checkpointing import checkpoint_digest
    from gradcem_torchrl.training.inference import find_checkpoint

    if resolved is None:  # once: a run checkpointing meanwhile is not mixed in
        resolved = find_checkpoint(checkpoint)
    digest = checkpoint_digest(resolved)
    runs = out / "runs"
    runs.mkdir(parents=True, exist_ok=True)

    # What a cached result must have been measured with to stand for this run.
    # The source as an absolute path: a cache made from one folder is read from any other.
    source = str(Path(checkpoint).resolve())
    measured = {"episodes": episodes, "seed": seed, "source": source, "device": device}
    measured["checkpoint_digest"] = digest

    # Each cached file read once: checked against this run, then kept or measured again.
    cache = {spec.text: _read_cached(runs / f"{spec.slug}.json", spec) for spec in specs}
    for spec in specs:
        _refuse_other_settings(runs / f"{spec.slug}.json", spec, cache[spec.text], measured)

    def one(spec: ControlSpec) -> tuple[ControlSpec, dict[str, Any], bool]:
        path = runs / f"{spec.slug}.json"
        cached = cache[spec.text]
        if cached is not None and all(_same(k, cached.get(k), v) for k, v in measured.items()):
            return spec, cached, True
        command = [sys.executable, "-m", "pipelines.evaluate", str(resolved), *spec.cli()]
        command += ["--episodes", str(episodes), "--seed", str(seed), "--json", str(path)]
        command += ["--device", device]
        env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
        done = subprocess.run(command, capture_output=True, text=True, env=env, check=False)
        if done.returncode != 0:
            raise RuntimeError(f"Evaluating {spec.text!r} failed:\n{done.stderr[-2000:]}")
        result = {**json.loads(path.read_text()), **measured, "spec": spec.text}
        write_atomic(path, json.dumps(result, indent=2))
        return spec, result, False

    results: dict[str, dict[str, Any]] = {}
    with ThreadPoolExecutor(max_workers=max(jobs, 1)) as pool:
        for spec, result, cached in pool.map(one, specs):
            results[spec.text] = result
            if on_result is not None:
                on_result(spec, result, cached)
    return results


_SETTINGS = ("episodes", "seed", "device", "source")
"""What a cached result must share with this benchmark run to be kept or replaced."""


def _same(key: str, cached: Any, measured: Any) -> bool:
    """Whether a cached setting is this run's: a ``source`` is the same checkpoint however
    its path is written (``./ckpt/``, an absolute path)."""
    if key == "source" and isinstance(cached, str):
        return Path(cached).resolve() == Path(measured).resolve()
    return cached == measured


def _refuse_other_settings(
    path: Path, spec: ControlSpec, cached: dict[str, Any] | None, measured: dict[str, Any]
) -> None:
    """Raises ``ValueError`` if ``cached`` (``path``'s) holds ``spec`` measured with other
    settings."""
    if cached is None:
        return
    differ = [k for k in _SETTINGS if k in cached and not _same(k, cached[k], measured[k])]
    if differ:
        was = ", ".join(f"{key}={cached[key]!r}" for key in differ)
        now = ", ".join(f"{key}={measured[key]!r}" for key in differ)
        raise ValueError(
            f"{path} holds {spec.text!r} measured with {was} (this run: {now}): give another "
            "--out, or delete the file to measure it again."
        )


def _read_cached(path: Path, spec: ControlSpec) -> dict[str, Any] | None:
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise RuntimeError(
            f"The cached result {path} of {spec.text!r} is unreadable ({err}); delete "
            "it to evaluate the spec again."
        ) from err


def time_specs(
    checkpoint: Path,
    specs: Sequence[ControlSpec],
    *,
    starts: int = 16,
    repeats: int = 5,
    seed: int = 0,
    device: str = "cpu",
) -> dict[str, float]:
    """Median ms per planning call of each spec in this process, round-robin, same latents,
    on one torch thread (as the one-thread evaluations, whatever the process was given).

    All planners plan over one loaded world model from the same ``starts`` latents (filtered
    from a random episode of the real env), one latent per call.
    """
    import torch

    from gradcem_torchrl.benchmarks.quality import observed_latents
    from gradcem_torchrl.benchmarks.timing import median_ms, time_interleaved
    from gradcem_torchrl.envs import make_env
    from gradcem_torchrl.training.builders import build_planner
    from gradcem_torchrl.training.inference import load_agent

    config, agent = load_agent(checkpoint, device=device)
    real = make_env(config.env)
    latents = observed_latents(agent.model, real, starts, seed=seed)
    planners = {
        spec.text: build_planner(
            spec.planner_config(config.planner), agent.model, agent.spec.action_spec()
        )
        for spec in specs
    }
    real.close()

    def call(planner: Any) -> Callable[[], Any]:
        calls = itertools.count()  # each planner's own: every spec plans from the same latents

        def run() -> Any:
            index = next(calls) % starts
            if hasattr(planner, "reset"):
                planner.reset()
            return planner(latents[index].clone())

        return run

    torch.manual_seed(seed)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with torch.no_grad():
            seconds = time_interleaved(
                {name: call(planner) for name, planner in planners.items()},
                repeats=repeats,
                device=device,
            )
    finally:
        torch.set_num_threads(threads)
    return {name: median_ms(values) for name, values in seconds.items()}
