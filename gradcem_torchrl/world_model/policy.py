"""The acting policy in the real environment: filter, plan, explore, predict."""

from __future__ import annotations

import math
import time

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase, unravel_key
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Unbounded
from torchrl.envs import TensorDictPrimer
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules.planners import MPCPlannerBase

from gradcem_torchrl.devices import synchronize
from gradcem_torchrl.world_model.model import PlaNetWorldModel

__all__ = ["PlaNetPolicy"]


class PlaNetPolicy(TensorDictModuleBase):
    """PlaNet's actor: encoder → posterior → planner → Gaussian exploration → prior step.

    At each real step it filters the state from the carried ``belief`` and the
    observation (the posterior's mean), plans from the latent ``(state, belief)`` only
    (never the pixels), adds ``N(0, noise²)`` exploration noise under TorchRL's RANDOM
    exploration type (none under DETERMINISTIC, e.g. in evaluation), clamps to
    ``[low, high]``, and writes the next belief to ``("next", "belief")``. The real env
    carries ``belief`` from step to step with :meth:`make_tensordict_primer`; at episode
    start (``is_init``, from :class:`~torchrl.envs.transforms.InitTracker`) the belief is
    PlaNet's initial one.

    Args:
        model (PlaNetWorldModel): the world model.
        planner (MPCPlannerBase): a planner over a
            :class:`~gradcem_torchrl.world_model.LatentImaginationEnv` of ``model``.

    Keyword Args:
        exploration_noise (float): std of the Gaussian exploration noise. Defaults to ``0.3``.
        action_key (NestedKey): where the action goes. Defaults to ``"action"``.
        diagnostics_key (NestedKey or None): where the planner's last plan goes (planned
            ``action_sequence``, predicted ``return``, per-iteration best and mean returns),
            for the episode logs; ``None`` or a planner without a ``plan_spec`` (TorchRL's
            own): nothing. Defaults to ``"planner"``.
        planning_ms_key (NestedKey or None): where the planner call's wall time (ms) goes,
            one value per batch entry, so that a collector's batches carry it from any
            worker process (the training logs their mean as ``collect/planning_ms``);
            ``None``: nothing. Defaults to ``"planning_ms"``.

    Examples:
        >>> from gradcem_torchrl import CEMPlanner
        >>> from gradcem_torchrl.world_model import LatentImaginationEnv, WorldModelConfig
        >>> from torchrl.data import Bounded
        >>> model = PlaNetWorldModel(WorldModelConfig("vector", observation_dim=3, action_dim=1))
        >>> planner = CEMPlanner(LatentImaginationEnv(model, Bounded(-1.0, 1.0, (1,))), 5, 2, 10, 2)
        >>> policy = PlaNetPolicy(model, planner)
        >>> td = TensorDict({"observation": torch.zeros(3), "belief": torch.zeros(200),
        ...                  "is_init": torch.ones(1, dtype=torch.bool)})
        >>> out = policy(td)
        >>> out["action"].shape, out["next", "belief"].shape
        (torch.Size([1]), torch.Size([200]))
    """

    def __init__(
        self,
        model: PlaNetWorldModel,
        planner: MPCPlannerBase,
        *,
        exploration_noise: float = 0.3,
        action_key: NestedKey = "action",
        diagnostics_key: NestedKey | None = "planner",
        planning_ms_key: NestedKey | None = "planning_ms",
    ) -> None:
        super().__init__()
        if not math.isfinite(exploration_noise) or exploration_noise < 0:
            raise ValueError(
                f"exploration_noise must be a non-negative number, got {exploration_noise}."
            )
        self.model = model
        self.planner = planner
        self.exploration_noise = exploration_noise
        self.action_key = action_key
        self.diagnostics_key = diagnostics_key
        self.planning_ms_key = planning_ms_key
        spec = planner.action_spec
        self.register_buffer("_low", spec.space.low.clone(), persistent=False)
        self.register_buffer("_high", spec.space.high.clone(), persistent=False)
        # Planner calls since the last pop_planning_ms, and their wall time: two numbers,
        # not a list (a worker's copy is never popped; its memory must not grow).
        self._planning_calls, self._planning_seconds = 0, 0.0
        plan_spec = getattr(planner, "plan_spec", None)
        self._plan_keys: list[str] = (
            list(plan_spec().keys()) if diagnostics_key is not None and plan_spec else []
        )
        obs = model.config.observation_key
        self.in_keys = [obs, "belief", "is_init"]
        diagnostics = [unravel_key((diagnostics_key, key)) for key in self._plan_keys]
        timing = [] if planning_ms_key is None else [planning_ms_key]
        self.out_keys = ["state", action_key, ("next", "belief"), *diagnostics, *timing]

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """The transform that gives the real env a zero ``belief`` at reset and carries it
        (one per env of a batched env)."""
        return TensorDictPrimer(
            belief=Unbounded((self.model.config.belief_size,)),
            default_value=0.0,
            expand_specs=True,  # a batched env: one belief per env
        )

    def pop_planning_ms(self) -> float:
        """Mean planning time per call (ms) since the last call of this method, and reset."""
        calls, seconds = self._planning_calls, self._planning_seconds
        self._planning_calls, self._planning_seconds = 0, 0.0
        return 1000.0 * seconds / calls if calls else float("nan")

    def batch_planning_ms(self, batch: TensorDictBase) -> float:
        """Mean planning time per call (ms) of the steps of a collected batch, which carry it
        under ``planning_ms_key`` from whichever process planned them; NaN for steps this
        policy did not plan: a collector's random seed steps, which lack the entry or (in
        worker collectors, whose buffers are laid out from the policy's outputs) hold 0."""
        key = self.planning_ms_key
        if key is None or key not in batch.keys(include_nested=True):
            return float("nan")
        values = batch.get(key).float()
        planned = values[values > 0]
        return planned.mean().item() if planned.numel() else float("nan")

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        model = self.model
        batch = tensordict.batch_size
        belief = tensordict.get("belief", None)
        if belief is None:
            raise KeyError(
                "PlaNetPolicy reads the carried 'belief', which the input lacks: append "
                "policy.make_tensordict_primer() to the real env's transforms (with an "
                "InitTracker for 'is_init')."
            )
        started = tensordict.get("is_init", None)
        if started is not None:
            belief = torch.where(started, model.initial_belief(batch), belief)
        observation = model.preprocess(tensordict.get(model.config.observation_key))
        state, _ = model.posterior(belief, model.encode(observation))
        # On the model's device: TorchRL's planners build their statistics on the input's.
        latent = TensorDict(
            {"state": state, "belief": belief}, batch_size=batch, device=state.device
        )
        if started is not None:
            latent.set("is_init", started)  # lets a warm-starting planner restart
        synchronize(state.device)  # the encoding's queued work is not planning
        begin = time.perf_counter()
        action = self.planner(latent).get(self.planner.out_keys[0])
        synchronize(state.device)  # a GPU's planning ends when its kernels have run
        seconds = time.perf_counter() - begin
        self._planning_calls += 1
        self._planning_seconds += seconds
        if exploration_type() == ExplorationType.RANDOM and self.exploration_noise > 0:
            action = action + self.exploration_noise * torch.randn_like(action)
        action = torch.maximum(torch.minimum(action, self._high), self._low)
        _, _, next_belief = model.transition(state, belief, action)
        tensordict.set("state", state)
        tensordict.set(self.action_key, action)
        tensordict.set(("next", "belief"), next_belief)
        if self._plan_keys:
            tensordict.set(self.diagnostics_key, self.planner.last_plan.select(*self._plan_keys))
        if self.planning_ms_key is not None:
            milliseconds = torch.full(batch, 1000.0 * seconds, device=action.device)
            tensordict.set(self.planning_ms_key, milliseconds)
        return tensordict
