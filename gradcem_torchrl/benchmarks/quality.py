"""Quality per compute: the predicted return of the plan against the planning time.

For each planner and each budget ``(G, T)`` of a sweep, ``runs`` independent planning
calls (batch 1, seeds ``seed + run``) are made from the given start states; each gives
the return of the plan it acts on (``planner.last_plan["return"]``: the objective's value
of the best evaluated sequence, i.e. the env's return for the toy env and the model's
predicted return for a world model) and its wall time. On a world model the acted-on plan
is also scored by the model in float32, so that a bf16 planner (``+bf16``) is compared with
its float32 twin on the same scale (:func:`precision_pairs`).
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import EnvBase
from torchrl.modules.planners import MPCPlannerBase

from gradcem_torchrl.benchmarks.latency import float32_returns
from gradcem_torchrl.benchmarks.specs import planner_on, planner_spec
from gradcem_torchrl.benchmarks.timing import synchronize
from gradcem_torchrl.world_model import LatentImaginationEnv, PlaNetWorldModel

__all__ = [
    "QualitySweep",
    "matched_budgets",
    "observed_latents",
    "pareto_front",
    "precision_pairs",
    "sweep_quality",
    "time_to_target",
]


@dataclass(frozen=True)
class QualitySweep:
    """The budgets swept: every ``(G, T)`` pair for every planner."""

    candidates: tuple[int, ...] = (10, 30, 100, 300, 1000)
    iterations: tuple[int, ...] = (1, 2, 5, 10, 20)
    planners: tuple[str, ...] = ("cem", "gradcem", "gradcem+stale", "grad")
    """Planner specs (:func:`~gradcem_torchrl.benchmarks.specs.planner_spec`)."""
    runs: int = 8
    """Independent planning calls per point (different seeds and, if given, starts)."""
    top_k_fraction: float = 0.1
    """K = max(2, round(fraction·G)), as PlaNet's 100 of 1000."""

    def top_k(self, candidates: int) -> int:
        return max(2, round(self.top_k_fraction * candidates))


def sweep_quality(
    env: EnvBase,
    starts: TensorDictBase,
    horizon: int,
    sweep: QualitySweep,
    *,
    seed: int = 0,
) -> list[dict[str, Any]]:
    """Return of the plan and planning time per planner and budget.

    Args:
        env (EnvBase): the planning env (batch-unlocked).
        starts (TensorDictBase): start states, batch ``[n]``; run ``i`` plans from
            ``starts[i % n]``.
        horizon (int): H.
        sweep (QualitySweep): budgets and planners.

    Keyword Args:
        seed (int): run ``i`` seeds torch with ``seed + i``.

    Returns:
        one row per planner, G and T: ``return_mean``, ``return_std``, ``return_sem`` (of
        ``plan_returns`` on a learned model, so that a bf16 row and a float32 one compare
        on one scale, as the Pareto fronts and times to target do; else of ``returns``),
        ``returns`` (every run's return as its planner computed it), ``plan_returns`` (on a
        learned model: every run's acted-on plan scored by the model in float32, whatever
        precision planned it; else ``None``),
        ``ms`` (median wall time per call, after one untimed call) and ``ms_all``.

    Examples:
        >>> from gradcem_torchrl.envs import PointMassEnv
        >>> env = PointMassEnv.single_obstacle(dims=2, horizon=10)
        >>> sweep = QualitySweep(candidates=(10,), iterations=(2,), planners=("cem",), runs=2)
        >>> rows = sweep_quality(env, env.reset().unsqueeze(0), 10, sweep)
        >>> [(r["planner"], r["candidates"], r["iterations"], len(r["returns"])) for r in rows]
        [('cem', 10, 2, 2)]
    """
    rows = []
    for name in sweep.planners:
        for candidates in sweep.candidates:
            for iterations in sweep.iterations:
                config = planner_spec(
                    name,
                    planning_horizon=horizon,
                    optim_steps=iterations,
                    num_candidates=candidates,
                    top_k=sweep.top_k(candidates),
                )
                planner = planner_on(config, env)
                _plan_once(planner, starts, env, seed, 0)  # untimed: compilation, first calls
                runs = [_plan_once(planner, starts, env, seed, run) for run in range(sweep.runs)]
                rows.append(_row(name, candidates, iterations, config.top_k, runs))
    return rows


def _plan_once(
    planner: MPCPlannerBase, starts: TensorDictBase, env: EnvBase, seed: int, run: int
) -> tuple[float, float, float | None]:
    """Run ``run``'s planning call: its return, seconds and (learned models) float32 return."""
    device = torch.device(env.device) if env.device is not None else torch.device("cpu")
    planner.reset()  # independent runs: no warm start from the previous run's plan
    torch.manual_seed(seed + run)
    start = starts[run % starts.batch_size[0]].clone()
    synchronize(device)
    begin = time.perf_counter()
    with torch.no_grad():
        planner(start)
    synchronize(device)
    seconds = time.perf_counter() - begin
    plan = planner.last_plan
    scored = None
    if isinstance(env, LatentImaginationEnv):
        sequence = plan["action_sequence"][None]  # [1, H, A]: one candidate
        scored = float(float32_returns(env, start, sequence))
    return float(plan["return"]), seconds, scored


def _row(
    name: str, candidates: int, iterations: int, top_k: int, runs: list[tuple]
) -> dict[str, Any]:
    returns, seconds, scored = (list(column) for column in zip(*runs, strict=True))
    compared = returns if scored[0] is None else scored  # a learned model: all in float32
    std = statistics.pstdev(compared) if len(compared) > 1 else 0.0
    return {
        "planner": name,
        "candidates": candidates,
        "iterations": iterations,
        "top_k": top_k,
        "return_mean": statistics.fmean(compared),
        "return_std": std,
        "return_sem": std / math.sqrt(max(len(returns) - 1, 1)),
        "returns": returns,
        "plan_returns": None if scored[0] is None else scored,
        "ms": 1000.0 * statistics.median(seconds),
        "ms_all": [1000.0 * s for s in seconds],
    }


def precision_pairs(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Each ``+bf16`` planner against the same spec in float32 at the same G and T.

    Both plan from the same starts with the same seeds, so the per-run differences of
    their plans' float32 returns (``plan_returns``) are paired; ``difference`` is their
    mean, ``difference_sem`` its standard error.

    Examples:
        >>> rows = [dict(planner=p, candidates=10, iterations=2, plan_returns=r, ms=ms)
        ...         for p, r, ms in [("cem", [1.0, 2.0, 3.0], 9.0),
        ...                          ("cem+bf16", [1.0, 1.5, 3.5], 4.0)]]
        >>> pair = precision_pairs(rows)[0]
        >>> pair["planner"], pair["difference"], pair["ms_ratio"]
        ('cem', 0.0, 0.4444444444444444)
    """
    pairs = []
    for row in rows:
        variants = row["planner"].split("+")
        if "bf16" not in variants or row.get("plan_returns") is None:
            continue
        base_name = "+".join(v for v in variants if v != "bf16")
        base = next(
            (
                r
                for r in rows
                if r["planner"] == base_name
                and (r["candidates"], r["iterations"]) == (row["candidates"], row["iterations"])
            ),
            None,
        )
        if base is None or base.get("plan_returns") is None:
            continue
        low, full = row["plan_returns"], base["plan_returns"]
        differences = [a - b for a, b in zip(low, full, strict=True)]
        spread = statistics.pstdev(differences) if len(differences) > 1 else 0.0
        pairs.append(
            {
                "planner": base_name,
                "candidates": row["candidates"],
                "iterations": row["iterations"],
                "float32": statistics.fmean(full),
                "bfloat16": statistics.fmean(low),
                "difference": statistics.fmean(differences),
                "difference_sem": spread / math.sqrt(max(len(differences) - 1, 1)),
                "runs": len(differences),
                "ms_ratio": row["ms"] / base["ms"],
            }
        )
    return pairs


def pareto_front(rows: Sequence[dict[str, Any]], planner: str) -> list[dict[str, Any]]:
    """The planner's budgets that no faster budget beats: the best return within a time.

    Examples:
        >>> rows = [dict(planner="cem", ms=1.0, return_mean=-3.0),
        ...         dict(planner="cem", ms=2.0, return_mean=-4.0),
        ...         dict(planner="cem", ms=3.0, return_mean=-1.0)]
        >>> [row["ms"] for row in pareto_front(rows, "cem")]
        [1.0, 3.0]
    """
    front, best = [], -math.inf
    for row in sorted((r for r in rows if r["planner"] == planner), key=lambda r: r["ms"]):
        if row["return_mean"] > best:
            front.append(row)
            best = row["return_mean"]
    return front


def time_to_target(
    rows: Sequence[dict[str, Any]], fractions: Sequence[float] = (0.5, 0.9, 0.99)
) -> list[dict[str, Any]]:
    """The cheapest budget at which each planner's mean return reaches a target.

    Targets are ``worst + f·(best − worst)`` of the mean returns over all rows, for each
    fraction ``f``. A planner that never reaches a target gets ``ms = None``.

    Examples:
        >>> rows = [dict(planner="a", ms=1.0, return_mean=0.0, candidates=10, iterations=1),
        ...         dict(planner="a", ms=5.0, return_mean=1.0, candidates=10, iterations=5),
        ...         dict(planner="b", ms=2.0, return_mean=1.0, candidates=30, iterations=1)]
        >>> [(r["planner"], r["ms"]) for r in time_to_target(rows, [0.9])]
        [('a', 5.0), ('b', 2.0)]
    """
    means = [row["return_mean"] for row in rows]
    best, worst = max(means), min(means)
    planners = list(dict.fromkeys(row["planner"] for row in rows))
    results = []
    for fraction in fractions:
        target = worst + fraction * (best - worst)
        for planner in planners:
            reached = [r for r in pareto_front(rows, planner) if r["return_mean"] >= target]
            first = reached[0] if reached else None
            results.append(
                {
                    "fraction": fraction,
                    "target": target,
                    "planner": planner,
                    "ms": first["ms"] if first else None,
                    "candidates": first["candidates"] if first else None,
                    "iterations": first["iterations"] if first else None,
                    "return_mean": first["return_mean"] if first else None,
                }
            )
    return results


def matched_budgets(
    rows: Sequence[dict[str, Any]], small: str = "gradcem", large: str = "cem"
) -> list[dict[str, Any]]:
    """``small`` at its smallest population against ``large`` at its largest, per T.

    ``matches`` is ``True`` where ``small``'s mean return is not below ``large``'s by more
    than two standard errors of the difference (of the paired per-run differences when both
    rows hold as many ``returns``: run ``i`` of every planner starts from the same state).
    """
    found = [r for r in rows if r["planner"] == small], [r for r in rows if r["planner"] == large]
    if not found[0] or not found[1]:
        return []
    g_small = min(r["candidates"] for r in found[0])
    g_large = max(r["candidates"] for r in found[1])
    results = []
    for iterations in sorted({r["iterations"] for r in rows}):
        a = _find(found[0], g_small, iterations)
        b = _find(found[1], g_large, iterations)
        if a is None or b is None:
            continue
        margin = 2 * _difference_sem(a, b)
        results.append(
            {
                "iterations": iterations,
                f"{small}_candidates": g_small,
                f"{small}_return": a["return_mean"],
                f"{small}_ms": a["ms"],
                f"{large}_candidates": g_large,
                f"{large}_return": b["return_mean"],
                f"{large}_ms": b["ms"],
                "difference": a["return_mean"] - b["return_mean"],
                "matches": a["return_mean"] >= b["return_mean"] - margin,
            }
        )
    return results


def _difference_sem(a: dict[str, Any], b: dict[str, Any]) -> float:
    runs_a, runs_b = a.get("returns"), b.get("returns")
    if runs_a and runs_b and len(runs_a) == len(runs_b) and len(runs_a) > 1:
        differences = [x - y for x, y in zip(runs_a, runs_b, strict=True)]
        return statistics.pstdev(differences) / math.sqrt(len(differences) - 1)
    return math.hypot(a["return_sem"], b["return_sem"])


def _find(rows: Sequence[dict[str, Any]], candidates: int, iterations: int) -> dict | None:
    for row in rows:
        if row["candidates"] == candidates and row["iterations"] == iterations:
            return row
    return None


def observed_latents(
    model: PlaNetWorldModel, real_env: EnvBase, count: int, *, steps: int = 100, seed: int = 0
) -> TensorDictBase:
    """``count`` start latents ``[count]`` filtered from ``steps`` random-action steps of
    ``real_env``.

    Each episode is observed by :meth:`PlaNetWorldModel.observe` on its own (from the zero
    latent, as in training: an episode shorter than ``steps`` is followed by another, never
    filtered on across the reset). The latents (posterior mean state, belief) are taken at
    evenly spaced steps, past each episode's first ``steps // 10`` (the filter's warm-up;
    an episode shorter than that gives its last step's).
    """
    torch.manual_seed(seed)
    real_env.set_seed(seed)
    keys = ["action", ("next", model.config.observation_key), ("next", "reward")]
    states, beliefs, seen = [], [], 0
    while seen < steps:
        episode = real_env.rollout(steps - seen, break_when_any_done=True)
        with torch.no_grad():
            observed = model.observe(episode.select(*keys).unsqueeze(0).to(model_device(model)))
        warmup = min(steps // 10, episode.batch_size[0] - 1)
        states.append(observed[0, warmup:]["next", "posterior_mean"])
        beliefs.append(observed[0, warmup:]["next", "belief"])
        seen += episode.batch_size[0]
    state, belief = torch.cat(states), torch.cat(beliefs)
    index = torch.linspace(0, state.shape[0] - 1, count).long()
    return TensorDict(
        {"state": state[index], "belief": belief[index]},
        batch_size=[count],
        device=model_device(model),
    )


def model_device(model: torch.nn.Module) -> torch.device:
    return next(model.parameters()).device
