"""Device helpers shared by the policy, the evaluation and the benchmarks."""

from __future__ import annotations

import torch

__all__ = ["synchronize"]


def synchronize(device: torch.device | str) -> None:
    """Waits for the device's queued work, so that a wall-clock reading after it counts that
    work (CUDA runs kernels asynchronously); a no-op on CPU.

    Examples:
        >>> synchronize("cpu")
    """
    device = torch.device(device)
    if device.type == "cuda":
        torch.cuda.synchronize(device)
