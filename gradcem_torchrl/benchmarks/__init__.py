"""Planner benchmarks: latency against TorchRL's planners, and quality per compute."""

from gradcem_torchrl.benchmarks.latency import (
    BASELINE,
    LATENCY_PLANNERS,
    LatencyCase,
    ModelSize,
    float32_returns,
    grid,
    latent_planning_env,
    measure_case,
    plan_returns,
    planner_config,
    random_start,
)
from gradcem_torchrl.benchmarks.quality import (
    QualitySweep,
    matched_budgets,
    observed_latents,
    pareto_front,
    precision_pairs,
    sweep_quality,
    time_to_target,
)
from gradcem_torchrl.benchmarks.specs import VARIANTS, planner_on, planner_spec
from gradcem_torchrl.benchmarks.timing import (
    device_label,
    machine_info,
    median_ms,
    peak_memory_bytes,
    profile_call,
    time_interleaved,
)

__all__ = [
    "BASELINE",
    "LATENCY_PLANNERS",
    "VARIANTS",
    "LatencyCase",
    "ModelSize",
    "QualitySweep",
    "device_label",
    "float32_returns",
    "grid",
    "latent_planning_env",
    "machine_info",
    "matched_budgets",
    "measure_case",
    "median_ms",
    "observed_latents",
    "pareto_front",
    "peak_memory_bytes",
    "plan_returns",
    "planner_config",
    "planner_on",
    "planner_spec",
    "precision_pairs",
    "profile_call",
    "random_start",
    "sweep_quality",
    "time_interleaved",
    "time_to_target",
]
