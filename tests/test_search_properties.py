"""Property tests of the search's invariants over random shapes, budgets and objectives."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from gradcem_torchrl.planners import SearchConfig, optimize_sequences

BATCHES = [(), (2,), (2, 3)]


KINDS = ("gradcem", "cem", "cem_elites", "grad")


@st.composite
def problems(draw, kinds=KINDS, min_steps=1, ranks=("rescore", "stale")):
    """A search problem; ``kinds``, ``min_steps`` and ``ranks`` narrow what is drawn."""
    batch = draw(st.sampled_from(BATCHES))
    horizon, dims = draw(st.integers(1, 4)), draw(st.integers(1, 3))
    candidates = draw(st.integers(2, 12))
    kind = draw(st.sampled_from(kinds))
    base = dict(
        num_candidates=candidates,
        top_k=draw(st.integers(1, candidates - 1)),
        optim_steps=draw(st.integers(min_steps, 4)),
    )
    if kind == "gradcem":
        base |= dict(
            optimizer=draw(st.sampled_from(["sgd", "rmsprop", "adam"])),
            rank=draw(st.sampled_from(ranks)),
            lr=draw(st.sampled_from([0.0, 0.01, 0.3])),
        )
    elif kind == "grad":
        base |= dict(top_k=None, optimizer=draw(st.sampled_from(["sgd", "adam"])))
    else:
        base |= dict(keep_elites=kind == "cem_elites")
    config = SearchConfig(**base)
    method = "cem" if kind.startswith("cem") else kind
    seed = draw(st.integers(0, 2**16))
    bounded = draw(st.booleans())
    return batch, horizon, dims, config, method, seed, bounded


def objective_for(seed: int, dims: int):
    """A smooth, non-separable objective with a random target and coupling."""
    gen = torch.Generator().manual_seed(seed)
    target = torch.rand(dims, generator=gen) * 2 - 1
    coupling = torch.randn(dims, dims, generator=gen) * 0.3

    def objective(actions: torch.Tensor) -> torch.Tensor:
        mixed = actions + torch.tanh(actions) @ coupling
        return -((mixed - target) ** 2).sum((-2, -1))

    return objective


def run(problem, objective):
    batch, horizon, dims, config, method, seed, bounded = problem
    torch.manual_seed(seed)
    shape = (*batch, horizon, dims)
    bounds = dict(low=-torch.ones(dims) * 0.8, high=torch.ones(dims) * 0.8) if bounded else {}
    mean, std = torch.zeros(shape), torch.ones(shape)
    return optimize_sequences(objective, mean, std, config, method=method, **bounds)


@settings(max_examples=40, deadline=None)
@given(problems())
def test_the_returned_plan_is_the_best_evaluated_and_in_bounds(problem):
    batch, horizon, dims, _, _, seed, bounded = problem
    objective = objective_for(seed, dims)
    plan = run(problem, objective)
    sequence = plan["action_sequence"]
    assert sequence.shape == (*batch, horizon, dims)
    # Its return is the objective's value of it, and never below any iteration's best.
    torch.testing.assert_close(objective(sequence.unsqueeze(-3)).squeeze(-1), plan["return"])
    best_seen = plan["iteration_best_return"].amax(-1)
    assert bool((plan["return"] >= best_seen - 1e-5).all())
    if bounded:
        assert bool((sequence.abs() <= 0.8 + 1e-6).all())


# The searches that keep their elites, over two iterations or more; not the stale ranking,
# which ranks a population it never scored.
@settings(max_examples=30, deadline=None)
@given(problems(kinds=("gradcem", "cem_elites"), min_steps=2, ranks=("rescore",)))
def test_the_k_elites_of_one_iteration_are_in_the_next(problem):
    _, horizon, dims, config, _, seed, _ = problem
    objective = objective_for(seed, dims)
    seen: list[torch.Tensor] = []

    def recording(actions: torch.Tensor) -> torch.Tensor:
        seen.append(actions.detach().clone())
        return objective(actions)

    run(problem, recording)
    per_iteration = len(seen) // config.optim_steps  # 2 (gradient + rescore) or 1 calls
    for t in range(config.optim_steps - 1):
        ranked = seen[per_iteration * (t + 1) - 1]  # the population ranked at iteration t
        top = objective(ranked).argsort(-1, descending=True)[..., : config.top_k]
        entering = seen[per_iteration * (t + 1)]  # the population of iteration t + 1
        index = top[..., None, None].expand(*top.shape, horizon, dims)
        gather = top.dim() - 1
        torch.testing.assert_close(entering.gather(gather, index), ranked.gather(gather, index))


@pytest.mark.parametrize("kind", ["gradcem", "cem"])
@settings(max_examples=15, deadline=None)
@given(fraction=st.floats(0.05, 1.0), seed=st.integers(0, 1000))
def test_nan_returns_are_reported_never_returned(kind, fraction, seed):
    def poisoned(actions: torch.Tensor) -> torch.Tensor:
        values = -(actions**2).sum((-2, -1))
        mask = torch.rand(values.shape, generator=torch.Generator().manual_seed(seed)) < fraction
        mask.view(-1)[0] = True
        return torch.where(mask, torch.nan, values)

    config = SearchConfig(10, 3, 2)
    with pytest.raises(FloatingPointError, match="NaN"):
        optimize_sequences(poisoned, torch.zeros(3, 2), torch.ones(3, 2), config, method=kind)
