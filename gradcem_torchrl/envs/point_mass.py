"""The point-mass toy environment of Bharadhwaj, Xie & Shkurti (L4DC 2020), Section 4.1.

A mass in ``D`` dimensions, driven by forces, must reach the high-reward region around
``1_D`` while soft-contact circular obstacles (acting on dimensions 0-1 only) push it
back. Everything is written in plain differentiable torch so that planners get exact
gradients of the return with respect to the actions.
"""

from __future__ import annotations

import dataclasses

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from gradcem_torchrl.envs.point_mass_config import PointMassConfig

__all__ = ["PointMassConfig", "PointMassEnv"]

_DIST_EPS = 1e-6  # guards the division by the distance to the centre
_POW_EPS = 1e-16  # the released code adds it before ``pow(0.3)`` (see PointMassEnv)


class PointMassEnv(EnvBase):
    """Differentiable point mass among soft circular obstacles (paper Section 4.1).

    State: ``"position"`` and ``"velocity"`` (``[D]``) and ``"step_count"`` (``[1]``,
    int64); reset puts the mass at the origin at rest. One step with action ``a``
    (semi-implicit Euler, ``F_obs`` evaluated at the *old* position):

    ``v' = v + dt·(tanh(a) + F_obs(p))/m``, ``p' = p + dt·v'``, ``n' = n + 1``.

    The reward is sparse, as in the released code: ``-‖p' - 1_D‖²`` on the step where
    ``n' == H - 1`` (after the 49th of 50 actions), 0 otherwise. ``done``/``truncated``
    turn ``True`` once ``n' >= H``; ``terminated`` is always ``False``.

    Obstacles push only along dims 0-1 (cylinders when ``D > 2``). With offset
    ``c = p[:2] - centre``, ``d = ‖c‖`` and penetration ``pen = clamp(r - d, 0, r)``:

    - ``variant="reference"``: ``F = k·c·(pen/(d+1e-6) + 1e-16)^0.3``, exactly as the
      released code. Note that the ``1e-16`` makes the force *not* zero outside an
      obstacle: each one adds ``k·(1e-16)^0.3·c ≈ 1.6e-5·k·c`` everywhere (a weak
      repulsion from the centre that grows with ``N²`` in the grid setting).
    - ``variant="paper"``: a linear spring ``F = k·pen·c/(d+1e-6)``, exactly zero outside.

    The env is batch-unlocked: ``reset``/``step`` follow the batch of the input
    tensordict, and tensors keep the dtype of the incoming data (float64 works).
    :meth:`rollout_returns` and :meth:`rollout_states` roll whole action sequences out
    with the same :meth:`step_dynamics` that :meth:`_step` uses.

    Args:
        config (PointMassConfig, optional): task description; built from ``kwargs`` if omitted.

    Keyword Args:
        device (torch.device, optional): device of the env, its specs and obstacles.
        **kwargs: fields of :class:`PointMassConfig` (override those of ``config``).

    Reference: Bharadhwaj, Xie & Shkurti, "Model-Predictive Control via Cross-Entropy
    and Gradient-Based Optimization", L4DC 2020; code: github.com/homangab/gradcem.

    Examples:
        >>> env = PointMassEnv.single_obstacle(dims=2)
        >>> td = env.reset()
        >>> actions = torch.zeros(8, env.horizon, 2, requires_grad=True)
        >>> returns = env.rollout_returns(td, actions)
        >>> returns.shape, returns.requires_grad
        (torch.Size([8]), True)
        >>> env.rollout(3)["next", "position"].shape
        torch.Size([3, 2])
    """

    batch_locked = False
    _supports_set_state = True

    def __init__(
        self,
        config: PointMassConfig | None = None,
        *,
        device: torch.device | str | None = None,
        **kwargs,
    ) -> None:
        if config is None:
            config = PointMassConfig(**kwargs)
        elif kwargs:
            config = dataclasses.replace(config, **kwargs)
        super().__init__(device=device)
        self.config = config
        centres = config.obstacle_centres()
        self.register_buffer("centres", centres if device is None else centres.to(device))
        self._make_specs()

    @classmethod
    def single_obstacle(
        cls,
        dims: int = 2,
        *,
        variant: str = "reference",
        hard_contact: bool = False,
        device: torch.device | str | None = None,
        **kwargs,
    ) -> PointMassEnv:
        """The single-obstacle setting of Fig. 2 / Fig. 3a (soft contact by default)."""
        return cls(
            PointMassConfig(
                dims=dims, variant=variant, obstacles="single", hard_contact=hard_contact, **kwargs
            ),
            device=device,
        )

    @classmethod
    def obstacle_grid(
        cls,
        n: int = 5,
        *,
        variant: str = "reference",
        seed: int = 0,
        layout: str = "seeded",
        dims: int = 2,
        hard_contact: bool | None = None,
        device: torch.device | str | None = None,
        **kwargs,
    ) -> PointMassEnv:
        """The ``n×n`` obstacle grid of Fig. 3b / Fig. 4.

        ``hard_contact=None`` means the paper's setting: hard contact for
        ``variant="paper"`` (k = 400); the reference variant always uses its k = 300.
        """
        if hard_contact is None:
            hard_contact = variant == "paper"
        return cls(
            PointMassConfig(
                dims=dims,
                variant=variant,
                obstacles="grid",
                grid_size=n,
                hard_contact=hard_contact,
                seed=seed,
                layout=layout,
                **kwargs,
            ),
            device=device,
        )

    @property
    def dims(self) -> int:
        return self.config.dims

    @property
    def horizon(self) -> int:
        return self.config.horizon

    @property
    def variant(self) -> str:
        return self.config.variant

    @property
    def dt(self) -> float:
        return self.config.dt

    @property
    def radius(self) -> float:
        return self.config.radius

    @property
    def stiffness(self) -> float:
        return self.config.stiffness

    def extra_repr(self) -> str:
        return repr(self.config)

    def _make_specs(self) -> None:
        d = self.dims
        obs = Composite(
            position=Unbounded(shape=(d,), dtype=torch.float32, device=self.device),
            velocity=Unbounded(shape=(d,), dtype=torch.float32, device=self.device),
            step_count=Unbounded(shape=(1,), dtype=torch.int64, device=self.device),
            shape=(),
            device=self.device,
        )
        self.observation_spec = obs
        self.state_spec = obs.clone()
        self.action_spec = Unbounded(shape=(d,), dtype=torch.float32, device=self.device)
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32, device=self.device)
        flag = Categorical(2, shape=(1,), dtype=torch.bool, device=self.device)
        self.full_done_spec = Composite(
            done=flag.clone(),
            terminated=flag.clone(),
            truncated=flag.clone(),
            shape=(),
            device=self.device,
        )

    def obstacle_force(self, position: torch.Tensor) -> torch.Tensor:
        """Total obstacle force at ``position`` (``[..., D]`` -> ``[..., D]``, zero on dims >= 2).

        Computed in the dtype of ``position``; see the class docstring for the formulas.
        """
        cfg = self.config
        radius = cfg.radius
        offset = position[..., None, :2] - self.centres.to(position.dtype)  # [..., M, 2]
        dist = offset.norm(dim=-1, keepdim=True)
        ratio = (radius - dist).clamp(0.0, radius) / (dist + _DIST_EPS)
        if cfg.variant == "reference":
            ratio = (ratio + _POW_EPS).pow(0.3)
        force = (cfg.stiffness * offset * ratio).sum(-2)
        return torch.cat([force, torch.zeros_like(position[..., 2:])], dim=-1)

    def step_dynamics(
        self,
        position: torch.Tensor,
        velocity: torch.Tensor,
        step_count: torch.Tensor,
        action: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """One pure, differentiable step shared by :meth:`_step` and the rollout helpers.

        Args:
            position, velocity (Tensor): ``[..., D]``.
            step_count (Tensor): ``[..., 1]`` integer count *before* the step.
            action (Tensor): ``[..., D]`` raw action (``tanh`` is applied here).

        Returns:
            ``(position, velocity, step_count, reward)`` after the step; ``reward`` is
            ``[..., 1]``, broadcast over the inputs' leading dims.
        """
        accel = (torch.tanh(action) + self.obstacle_force(position)) / self.config.mass
        velocity = velocity + self.dt * accel
        position = position + self.dt * velocity
        step_count = step_count + 1
        sq_dist = (position - 1.0).pow(2).sum(-1, keepdim=True)
        reward = torch.where(step_count == self.horizon - 1, -sq_dist, torch.zeros_like(sq_dist))
        return position, velocity, step_count, reward

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        position, velocity, step_count = self._state(tensordict)
        action = tensordict.get("action", None)
        expected = [*tensordict.batch_size, self.dims]
        if action is None or list(action.shape) != expected:  # never a broadcast, as the state
            raise ValueError(
                f"PointMassEnv needs an 'action' of shape {expected} for batch "
                f"{list(tensordict.batch_size)}, got "
                f"{None if action is None else list(action.shape)}."
            )
        position, velocity, step_count, reward = self.step_dynamics(
            position, velocity, step_count, action
        )
        truncated = step_count >= self.horizon
        return TensorDict(
            {
                "position": position,
                "velocity": velocity,
                "step_count": step_count,
                "reward": reward,
                "done": truncated,
                "terminated": torch.zeros_like(truncated),
                "truncated": truncated,
            },
            batch_size=tensordict.batch_size,
            device=self.device,
        )

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        shape = self.batch_size if tensordict is None else tensordict.batch_size
        if kwargs.get("set_state") and tensordict is not None and "position" in tensordict:
            position = tensordict.get("position")
            velocity = tensordict.get("velocity", torch.zeros_like(position))
            step_count = tensordict.get(
                "step_count", torch.zeros((*shape, 1), dtype=torch.int64, device=position.device)
            )
        else:
            position = torch.zeros((*shape, self.dims), device=self.centres.device)
            velocity = torch.zeros_like(position)
            step_count = torch.zeros((*shape, 1), dtype=torch.int64, device=position.device)
        truncated = step_count >= self.horizon
        return TensorDict(
            {
                "position": position,
                "velocity": velocity,
                "step_count": step_count,
                "done": truncated,
                "terminated": torch.zeros_like(truncated),
                "truncated": truncated,
            },
            batch_size=shape,
            device=self.device,
        )

    def _set_seed(self, seed: int | None) -> None:
        # The dynamics are deterministic; the only randomness (the grid jitter) is
        # fixed by ``config.seed`` at construction.
        return None

    def _start_state(
        self, tensordict: TensorDictBase, actions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        batch = tuple(tensordict.batch_size)
        if actions.ndim != len(batch) + 3 or tuple(actions.shape[: len(batch)]) != batch:
            raise ValueError(
                f"actions must have shape [*batch, G, H, D] with batch={list(batch)}, "
                f"got {list(actions.shape)}"
            )
        if actions.shape[-1] != self.dims:
            raise ValueError(f"actions' last dim must be dims={self.dims}, got {actions.shape[-1]}")
        return tuple(value.unsqueeze(-2) for value in self._state(tensordict))  # type: ignore[return-value]

    def _state(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``position``, ``velocity``, ``step_count``, checked: a clear error, never a broadcast."""
        batch = tuple(tensordict.batch_size)
        expected = {"position": (self.dims,), "velocity": (self.dims,), "step_count": (1,)}
        values = []
        for key, tail in expected.items():
            value = tensordict.get(key, None)
            if value is None:
                raise KeyError(
                    f"PointMassEnv's state lacks {key!r}: a start state needs 'position', "
                    "'velocity' and 'step_count' (env.reset() gives one)."
                )
            if tuple(value.shape) != (*batch, *tail):
                raise ValueError(
                    f"PointMassEnv's {key!r} must have shape {[*batch, *tail]} for batch "
                    f"{list(batch)}, got {list(value.shape)}."
                )
            values.append(value)
        return values[0], values[1], values[2]

    def rollout_returns(self, tensordict: TensorDictBase, actions: torch.Tensor) -> torch.Tensor:
        """Total reward of ``G`` candidate action sequences from the state in ``tensordict``.

        Pure (neither the env nor ``tensordict`` is modified) and differentiable w.r.t.
        ``actions`` (the graph stays connected even when every reward is 0).

        Args:
            tensordict (TensorDictBase): batch ``[*batch]`` holding ``"position"``,
                ``"velocity"`` and ``"step_count"`` of the start state.
            actions (Tensor): ``[*batch, G, H, D]``, any ``H >= 1``.

        Returns:
            Tensor of shape ``[*batch, G]``.

        Examples:
            >>> env = PointMassEnv.obstacle_grid(3, variant="paper")
            >>> td = env.reset(TensorDict(batch_size=[4]))
            >>> env.rollout_returns(td, torch.randn(4, 10, 50, 2)).shape
            torch.Size([4, 10])
        """
        position, velocity, step_count = self._start_state(tensordict, actions)
        total = actions.new_zeros(actions.shape[:-2])
        for t in range(actions.shape[-2]):
            position, velocity, step_count, reward = self.step_dynamics(
                position, velocity, step_count, actions[..., t, :]
            )
            total = total + reward.squeeze(-1)
        return total

    def rollout_states(self, tensordict: TensorDictBase, actions: torch.Tensor) -> torch.Tensor:
        """Positions visited by each action sequence, start included.

        Args:
            tensordict (TensorDictBase): start state, as in :meth:`rollout_returns`.
            actions (Tensor): ``[*batch, G, H, D]``.

        Returns:
            Tensor of shape ``[*batch, G, H + 1, D]``.

        Examples:
            >>> env = PointMassEnv.single_obstacle(dims=3)
            >>> env.rollout_states(env.reset(), torch.randn(5, 20, 3)).shape
            torch.Size([5, 21, 3])
        """
        position, velocity, step_count = self._start_state(tensordict, actions)
        positions = [position.expand(*actions.shape[:-2], self.dims)]
        for t in range(actions.shape[-2]):
            position, velocity, step_count, _ = self.step_dynamics(
                position, velocity, step_count, actions[..., t, :]
            )
            positions.append(position)
        return torch.stack(positions, dim=-2)
