"""The latent imagination environment the planners plan in."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import Tensor, nn
from torchrl.data import Composite, TensorSpec, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase

from gradcem_torchrl.precision import Precision, planning_dtype
from gradcem_torchrl.world_model.model import PlaNetWorldModel

__all__ = ["LatentImaginationEnv"]


class _ImaginedStep(nn.Module):
    """One imagined step: the prior's next state (its mean, or a sample) and the reward mean."""

    def __init__(self, model: PlaNetWorldModel, sample: bool) -> None:
        super().__init__()
        self.model = model
        self.sample = sample

    def forward(self, state: Tensor, belief: Tensor, action: Tensor) -> tuple[Tensor, ...]:
        mean, std, belief = self.model.transition(state, belief, action)
        state = mean + torch.randn_like(std) * std if self.sample else mean
        return state, belief, self.model.reward(state, belief)


class LatentImaginationEnv(ModelBasedEnvBase):
    """A batch-unlocked model-based env over PlaNet's prior and reward head.

    Its state is the latent ``("state", "belief")``; a step follows the prior (its mean by
    default, so planning is deterministic) and pays the reward head's mean, never a
    sample. It never terminates. :meth:`rollout_returns` is the direct, differentiable
    latent rollout that the planners call instead of ``env.rollout``; both give the
    same returns.

    Args:
        model (PlaNetWorldModel): the world model.
        action_spec (TensorSpec): the real environment's action spec.

    Keyword Args:
        sample (bool): follow samples of the prior instead of its means. Defaults to ``False``.
        precision (str): what :meth:`rollout_returns` computes in: ``"float32"``,
            ``"bfloat16"`` (a bf16 copy of the model, refreshed from its weights at every
            call; the returns and action-gradients come back in float32), or ``"auto"``
            (bf16 where the device has bf16 matrix units and the model is at least
            :data:`~gradcem_torchrl.precision.AUTO_MIN_WIDTH` wide). The step-by-step
            ``env.step`` path is always float32. Defaults to ``"float32"``.

    Examples:
        >>> from torchrl.data import Bounded
        >>> from gradcem_torchrl.world_model import WorldModelConfig
        >>> model = PlaNetWorldModel(WorldModelConfig("vector", observation_dim=3, action_dim=2))
        >>> env = LatentImaginationEnv(model, Bounded(-1.0, 1.0, (2,)))
        >>> start = env.reset(TensorDict(batch_size=[5]))
        >>> env.rollout(4, auto_reset=False, tensordict=start)["next", "reward"].shape
        torch.Size([5, 4, 1])
        >>> env.rollout_returns(start, torch.zeros(5, 7, 12, 2)).shape
        torch.Size([5, 7])
        >>> fast = LatentImaginationEnv(model, Bounded(-1.0, 1.0, (2,)), precision="bfloat16")
        >>> fast.rollout_returns(start, torch.zeros(5, 7, 12, 2)).dtype
        torch.float32
    """

    def __init__(
        self,
        model: PlaNetWorldModel,
        action_spec: TensorSpec,
        *,
        sample: bool = False,
        precision: Precision = "float32",
    ) -> None:
        if tuple(action_spec.shape[-1:]) != (model.config.action_dim,):
            raise ValueError(
                f"The action spec has shape {tuple(action_spec.shape)}; the model takes "
                f"actions of {model.config.action_dim} (WorldModelConfig.action_dim)."
            )
        step = TensorDictModule(
            _ImaginedStep(model, sample),
            in_keys=["state", "belief", "action"],
            out_keys=["state", "belief", "reward"],
        )
        device = next(model.parameters()).device
        super().__init__(step, device=device, batch_size=torch.Size([]))
        self.model = model
        self.sample = sample
        self.precision = precision
        width = min(model.config.belief_size, model.config.hidden_size)
        self.planning_dtype = planning_dtype(precision, device, width=width)
        """The dtype :meth:`rollout_returns` computes in (``precision`` on this device)."""
        self._copies: list[PlaNetWorldModel] = []  # the low-precision copy (not a submodule)
        config = model.config
        latent = Composite(
            state=Unbounded((config.state_size,), device=device),
            belief=Unbounded((config.belief_size,), device=device),
            device=device,
        )
        self.observation_spec = latent.clone()
        self.state_spec = latent.clone()
        self.action_spec = action_spec.clone().to(device)
        self.reward_spec = Unbounded((1,), device=device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        batch = tensordict.batch_size if tensordict is not None else self.batch_size
        start = self.state_spec.zero(batch)
        if tensordict is not None:
            start.update(tensordict.select(*self.state_spec.keys(), strict=False))
        return TensorDict(start, batch_size=batch, device=self.device)

    def rollout_returns(self, tensordict: TensorDictBase, actions: Tensor) -> Tensor:
        """Returns ``[*batch, G]`` of ``actions [*batch, G, H, A]`` from ``tensordict``'s latent."""
        entries = tensordict.keys()
        missing = [key for key in ("state", "belief") if key not in entries]
        if missing:
            raise ValueError(
                f"{type(self).__name__} plans from a latent 'state' and 'belief'; the input "
                f"lacks {' and '.join(map(repr, missing))} (its entries: "
                f"{sorted(map(str, tensordict.keys(True, True)))}). Encode the observation "
                "first (PlaNetPolicy does), or start from env.reset()."
            )
        state, belief = tensordict.get("state"), tensordict.get("belief")
        dtype = self.planning_dtype
        own = next(self.model.parameters()).dtype == dtype
        if own and dtype == state.dtype == actions.dtype:
            return self.model.imagine_returns(state, belief, actions, sample=self.sample)
        # Another planning precision than the model's dtype (a bf16 copy; a float32 one of a
        # model made float64), or inputs of another dtype (a float64 action spec): computed
        # in the planning dtype, returned in the actions'.
        model = self.model if own else self._model_in(dtype)
        returns = model.imagine_returns(
            state.to(dtype), belief.to(dtype), actions.to(dtype), sample=self.sample
        )
        return returns.to(actions.dtype)

    def _apply(self, fn, *args, **kwargs):
        """Moving the model (``model.to``, ``policy.to``) moves the env's specs and device
        too, as :meth:`~torchrl.envs.EnvBase.to` does, and re-picks ``"auto"`` precision."""
        module = super()._apply(fn, *args, **kwargs)
        device = next(self.model.parameters()).device
        if device != self.device:
            self.__dict__["_input_spec"] = self.input_spec.to(device)
            self.__dict__["_output_spec"] = self.output_spec.to(device)
            self._device = device
            width = min(self.model.config.belief_size, self.model.config.hidden_size)
            self.planning_dtype = planning_dtype(self.precision, device, width=width)
            self._copies.clear()
        return module

    @torch.compiler.disable
    def _model_in(self, dtype: torch.dtype) -> PlaNetWorldModel:
        """The copy of the model in ``dtype``, with the model's current weights.

        Outside any compiled graph (:func:`~gradcem_torchrl.planners.compiled_rollout`):
        building the copy and refreshing its weights run eagerly at every call, and the
        compiled rollout then reads the copy's weights."""
        device = self.model.device
        if not self._copies or self._copies[0].device != device:
            # Normal tensors even when first built under inference mode, so that a later
            # call outside it (a gradient planner's search) can refresh and use them; the
            # initialisation's draws (overwritten below) leave the global RNG where it was,
            # so that a resumed run draws what the uninterrupted one does.
            with torch.inference_mode(False), torch.random.fork_rng(devices=[]):
                copy = PlaNetWorldModel(self.model.config).to(device, dtype)
            self._copies[:] = [copy.requires_grad_(False).eval()]
        copy = self._copies[0]
        with torch.no_grad():
            for target, source in zip(_tensors(copy), _tensors(self.model), strict=True):
                target.copy_(source)
        return copy


def _tensors(model: nn.Module) -> list[Tensor]:
    return [*model.parameters(), *model.buffers()]
