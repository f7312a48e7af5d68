"""The point-mass task's configuration: dimensions, horizon, obstacles and the variant."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

__all__ = ["LAYOUTS", "OBSTACLE_SETTINGS", "VARIANTS", "PointMassConfig"]

VARIANTS = ("reference", "paper")
OBSTACLE_SETTINGS = ("single", "grid")
LAYOUTS = ("seeded", "authors")


@dataclass(frozen=True)
class PointMassConfig:
    """Frozen description of a point-mass task.

    Args:
        dims (int): dimension ``D`` of the position, velocity and action (``>= 2``).
        variant (str): ``"reference"`` (the authors' released code:
            ``F = k·c·(pen/d + 1e-16)^0.3``) or ``"paper"`` (the text of Section 4.1:
            a linear spring ``F = k·pen·c/d``). Both pay the released code's sparse
            reward, once at step ``H - 1``: Section 4.1 does not say when the reward is
            paid (Section 3's return sums ``r(s_h)`` over the horizon; a reward summed over
            every step is not offered). Defaults to ``"reference"``.
        obstacles (str): ``"single"`` (centre ``(0.5, 0.5)``, radius 0.5) or ``"grid"``
            (``N×N`` jittered centres on ``linspace(-0.7, 1.3, N)``, radius ``0.8/N``).
        grid_size (int): ``N`` for the grid setting (``>= 1``). Defaults to 5.
        hard_contact (bool): ``paper`` variant only: spring constant ×10 (400 instead
            of 40). The reference variant has no such switch (its grid setting already
            uses the "hard" ``k = 300``), so ``True`` raises. Defaults to ``False``.
        horizon (int): ``H``, episode length; ``dt = 2.5 / H`` and the sparse reward is
            paid when the step count reaches ``H - 1``. Defaults to 50.
        seed (int): seed of the grid jitter (a local generator; the global RNG is untouched).
        mass (float): the point mass ``m``. Defaults to 1.
        layout (str): how the grid jitter is drawn: ``"seeded"`` (independently per centre
            from a torch generator seeded with ``seed``) or ``"authors"`` (the released
            code's loop, see :meth:`obstacle_centres`). Defaults to ``"seeded"``.

    Reference: Bharadhwaj et al., "Model-Predictive Control via Cross-Entropy and
    Gradient-Based Optimization", L4DC 2020, Section 4.1.

    Examples:
        >>> cfg = PointMassConfig(dims=3, obstacles="grid", grid_size=4)
        >>> cfg.obstacle_centres().shape, cfg.radius, cfg.stiffness, cfg.dt
        (torch.Size([16, 2]), 0.2, 300.0, 0.05)
    """

    dims: int = 2
    variant: str = "reference"
    obstacles: str = "single"
    grid_size: int = 5
    hard_contact: bool = False
    horizon: int = 50
    seed: int = 0
    mass: float = 1.0
    layout: str = "seeded"

    def __post_init__(self) -> None:
        for name in ("dims", "grid_size", "horizon", "seed"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int):
                raise ValueError(f"{name} must be an int, got {value!r}")
        if self.dims < 2:
            raise ValueError(f"dims must be >= 2 (obstacles act on dims 0-1), got {self.dims}")
        if self.variant not in VARIANTS:
            raise ValueError(f"unknown variant {self.variant!r}; expected one of {VARIANTS}")
        if self.obstacles not in OBSTACLE_SETTINGS:
            raise ValueError(
                f"unknown obstacles {self.obstacles!r}; expected one of {OBSTACLE_SETTINGS}"
            )
        if self.grid_size < 1:
            raise ValueError(f"grid_size must be >= 1, got {self.grid_size}")
        if self.horizon < 2:
            raise ValueError(f"horizon must be >= 2 (reward is paid at H-1), got {self.horizon}")
        if not isinstance(self.mass, (int, float)) or not math.isfinite(self.mass):
            raise ValueError(f"mass must be a finite number, got {self.mass!r}")
        if self.mass <= 0:
            raise ValueError(f"mass must be > 0, got {self.mass}")
        if self.layout not in LAYOUTS:
            raise ValueError(f"unknown layout {self.layout!r}; expected one of {LAYOUTS}")
        if self.hard_contact and self.variant == "reference":
            raise ValueError(
                "hard_contact is only defined for variant='paper'; the reference grid "
                "setting already uses the stiff k=300 of the released code"
            )

    @property
    def dt(self) -> float:
        """Integration step ``2.5 / H``."""
        return 2.5 / self.horizon

    @property
    def radius(self) -> float:
        """Obstacle radius: 0.5 (single) or ``0.8 / N`` (grid)."""
        return 0.5 if self.obstacles == "single" else 0.8 / self.grid_size

    @property
    def stiffness(self) -> float:
        """Contact constant ``k`` (40 / 300 reference; 40 or 400 if hard, paper)."""
        if self.variant == "reference":
            return 40.0 if self.obstacles == "single" else 300.0
        return 400.0 if self.hard_contact else 40.0

    def obstacle_centres(self) -> torch.Tensor:
        """Obstacle centres in dims 0-1, float32 on CPU, shape ``[M, 2]`` (``M = N²`` for grid).

        Grid centres are ordered with dim 0 as the outer loop. With ``layout="seeded"`` each
        coordinate is jittered independently by ``U(-0.1/N, 0.1/N)`` drawn from
        ``torch.Generator().manual_seed(seed)``. With ``layout="authors"`` the released
        code's loop is replayed: draws from NumPy's legacy RNG seeded with ``seed`` (their
        ``np.random.seed(0)``), dim 0 then dim 1 per centre, and, through the loop's
        reassignment of its own variable, the dim-0 jitter accumulates along each column.
        """
        if self.obstacles == "single":
            return torch.tensor([[0.5, 0.5]])
        n = self.grid_size
        if self.layout == "authors":
            return _authors_layout(n, self.seed)
        axis = torch.linspace(-0.7, 1.3, n, dtype=torch.float64)
        grid = torch.stack(torch.meshgrid(axis, axis, indexing="ij"), dim=-1).reshape(-1, 2)
        gen = torch.Generator().manual_seed(self.seed)
        jitter = (torch.rand(grid.shape, generator=gen, dtype=torch.float64) * 2 - 1) * (0.1 / n)
        return (grid + jitter).to(torch.float32)


def _authors_layout(n: int, seed: int) -> torch.Tensor:
    """The grid of ``NavigateGTEnv`` (github.com/homangab/gradcem, ``mpc/test_energy.py``)."""
    import numpy as np

    rng = np.random.RandomState(seed)  # the stream np.random.seed(seed) gives the global RNG
    centres = []
    for x_pos in np.linspace(-0.7, 1.3, n):
        for y_pos in np.linspace(-0.7, 1.3, n):
            x_pos = x_pos + rng.uniform(-0.1 / n, 0.1 / n)
            y_pos = y_pos + rng.uniform(-0.1 / n, 0.1 / n)
            centres.append([x_pos, y_pos])
    return torch.tensor(centres, dtype=torch.float64).to(torch.float32)
