"""An independent, slow reference of Algorithm 1 (Grad+CEM), written from the paper.

No code is shared with ``gradcem_torchrl.planners``: a loop over candidates with plain
tensors, the same noise draws (same shapes, same order), and per-candidate RMSprop whose
state is zeroed when a candidate is redrawn. The library must match it step by step.
"""

from __future__ import annotations

import torch

from gradcem_torchrl.planners import SearchConfig, optimize_sequences

G, K, T, H, A = 8, 3, 4, 5, 2
LR, ALPHA, EPS, CLIP = 0.05, 0.99, 1e-8, 1.0
TARGET = torch.tensor([0.4, -0.3])


def returns_of(actions: torch.Tensor) -> torch.Tensor:
    """A non-separable objective over a ``[n, H, A]`` population: a chained point mass."""
    position = torch.zeros(actions.shape[0], A)
    total = torch.zeros(actions.shape[0])
    for step in range(H):
        position = position + 0.5 * torch.tanh(actions[:, step])
        total = total - ((position - TARGET) ** 2).sum(-1)
    return total


def reference(seed: int) -> dict[str, list]:
    torch.manual_seed(seed)
    mean, std = torch.zeros(H, A), torch.ones(H, A)
    population = [mean + std * noise for noise in torch.randn(G, H, A)]
    square = [torch.zeros(H, A) for _ in range(G)]
    trace: dict[str, list] = {"stepped": [], "ranked": [], "mean": [], "best": []}
    best_return, best_plan = -float("inf"), None
    bottom: list[int] = []
    for iteration in range(T):
        if iteration > 0:  # replace the bottom G - K with samples of the refitted Gaussian
            fresh = torch.randn(len(bottom), H, A)
            for slot, noise in zip(bottom, fresh, strict=True):
                population[slot] = mean + std * noise
                square[slot] = torch.zeros(H, A)  # a redrawn candidate starts afresh
        for slot in range(G):  # J = 1 gradient step on every candidate
            leaf = population[slot].clone().requires_grad_(True)
            value = returns_of(leaf[None])[0]
            (grad,) = torch.autograd.grad(value, leaf)
            if value.item() > best_return:
                best_return, best_plan = value.item(), population[slot].clone()
            norm = grad.norm(dim=-1, keepdim=True)
            grad = grad * torch.clamp(CLIP / (norm + 1e-6), max=1.0)
            square[slot] = ALPHA * square[slot] + (1 - ALPHA) * grad**2
            population[slot] = population[slot] + LR * grad / (square[slot].sqrt() + EPS)
        stacked = torch.stack(population)
        values = returns_of(stacked)  # evaluate after the step (Algorithm 1)
        for slot in range(G):
            if values[slot].item() > best_return:
                best_return, best_plan = values[slot].item(), population[slot].clone()
        order = sorted(range(G), key=lambda i: -values[i].item())
        elites = stacked[order[:K]]
        mean, std = elites.mean(0), elites.std(0, correction=0)
        bottom = order[K:]
        trace["stepped"].append(stacked.clone())
        trace["ranked"].append(order)
        trace["mean"].append(mean.clone())
        trace["best"].append(max(v.item() for v in values))
    trace["plan"] = [best_plan]
    return trace


def recording(seen: list[torch.Tensor]):
    """The objective, keeping a copy of every population it scores."""

    def objective(actions: torch.Tensor) -> torch.Tensor:
        seen.append(actions.detach().clone())
        return returns_of(actions)

    return objective


def test_the_library_follows_algorithm_1_step_by_step():
    for seed in range(3):
        expected = reference(seed)
        seen: list[torch.Tensor] = []
        objective = recording(seen)
        torch.manual_seed(seed)
        config = SearchConfig(
            G, K, T, optimizer="rmsprop", lr=LR, max_grad_norm=CLIP, rank="rescore"
        )
        plan = optimize_sequences(objective, torch.zeros(H, A), torch.ones(H, A), config)
        # Calls alternate: the gradient pass (pre-step population), then the rescoring.
        rescored = seen[1::2]
        assert len(rescored) == T
        for iteration in range(T):
            torch.testing.assert_close(rescored[iteration], expected["stepped"][iteration])
        torch.testing.assert_close(plan["mean"], expected["mean"][-1])
        torch.testing.assert_close(plan["action_sequence"], expected["plan"][0])
        torch.testing.assert_close(
            plan["iteration_best_return"], torch.tensor(expected["best"]), rtol=1e-5, atol=1e-5
        )


def test_the_top_k_survive_and_the_bottom_are_redrawn():
    expected = reference(0)
    seen: list[torch.Tensor] = []
    objective = recording(seen)
    torch.manual_seed(0)
    config = SearchConfig(G, K, T, optimizer="rmsprop", lr=LR, max_grad_norm=CLIP)
    optimize_sequences(objective, torch.zeros(H, A), torch.ones(H, A), config)
    for iteration in range(1, T):
        before = seen[2 * iteration]  # the population entering iteration `iteration`
        ranked = expected["ranked"][iteration - 1]
        previous = expected["stepped"][iteration - 1]
        kept, redrawn = ranked[:K], ranked[K:]
        torch.testing.assert_close(before[kept], previous[kept])  # elites carried over
        assert not torch.isclose(before[redrawn], previous[redrawn]).all(-1).all(-1).any()
