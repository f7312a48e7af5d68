"""Wall-clock timing (interleaved, median of repeats) and peak memory of planning calls."""

from __future__ import annotations

import contextlib
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

import torch
from torch.profiler import ProfilerActivity, profile

from gradcem_torchrl.devices import synchronize

__all__ = [
    "MATMUL_OPS",
    "device_label",
    "machine_info",
    "median_ms",
    "peak_memory_bytes",
    "profile_call",
    "synchronize",
    "time_interleaved",
]

MEMORY_METHOD = {
    "cpu": "torch.profiler CPU memory events: the peak of the running sum of the bytes "
    "allocated and freed by torch during one call, relative to its start",
    "cuda": "torch.cuda.max_memory_allocated during one call, minus the memory allocated before it",
}


def time_interleaved(
    calls: Mapping[str, Callable[[], Any]],
    *,
    repeats: int,
    warmup: int = 1,
    device: torch.device | str = "cpu",
) -> dict[str, list[float]]:
    """Seconds per call of each callable, measured round-robin.

    Each round calls every callable once, in a rotated order, so that a slow spell of a
    shared machine hits all of them alike; take the median of each list.

    Args:
        calls (Mapping[str, Callable]): the calls to time, by name.

    Keyword Args:
        repeats (int): timed rounds.
        warmup (int): untimed rounds first (compilation, allocator warm-up). Defaults to 1.
        device (torch.device or str): synchronised around each call. Defaults to CPU.

    Examples:
        >>> times = time_interleaved({"a": lambda: sum(range(100)), "b": lambda: 0}, repeats=3)
        >>> sorted(times), len(times["a"])
        (['a', 'b'], 3)
    """
    device = torch.device(device)
    names = list(calls)
    for _ in range(warmup):
        for name in names:
            calls[name]()
    seconds: dict[str, list[float]] = {name: [] for name in names}
    for round_ in range(repeats):
        shift = round_ % len(names)
        for name in names[shift:] + names[:shift]:
            synchronize(device)
            begin = time.perf_counter()
            calls[name]()
            synchronize(device)
            seconds[name].append(time.perf_counter() - begin)
    return seconds


def median_ms(seconds: list[float]) -> float:
    """The median of ``seconds`` in milliseconds."""
    return 1000.0 * statistics.median(seconds)


MATMUL_OPS = frozenset(
    {"aten::addmm", "aten::addmm_", "aten::mm", "aten::bmm", "aten::baddbmm", "aten::addbmm"}
)
"""The matrix-product kernels whose self time :func:`profile_call` sums (the bias copies
that ``addmm`` starts with are child ops, not counted)."""


def peak_memory_bytes(call: Callable[[], Any], device: torch.device | str = "cpu") -> int:
    """Peak extra memory that torch allocates during one ``call`` (see ``MEMORY_METHOD``).

    Examples:
        >>> peak_memory_bytes(lambda: torch.zeros(1000, 1000).sum()) >= 4_000_000
        True
    """
    return profile_call(call, device)["peak_bytes"]


def profile_call(call: Callable[[], Any], device: torch.device | str = "cpu") -> dict[str, Any]:
    """One profiled ``call``: its peak extra memory and, on CPU, its time in matrix products.

    Returns:
        ``peak_bytes`` (see ``MEMORY_METHOD``) and ``matmul_ms``: the self CPU time of the
        :data:`MATMUL_OPS` (``None`` on CUDA).

    Examples:
        >>> a = torch.randn(300, 300)
        >>> found = profile_call(lambda: (a @ a).relu())
        >>> found["matmul_ms"] > 0, found["peak_bytes"] >= 300 * 300 * 4
        (True, True)
    """
    device = torch.device(device)
    if device.type == "cuda":
        synchronize(device)
        before = torch.cuda.memory_allocated(device)
        torch.cuda.reset_peak_memory_stats(device)
        call()
        synchronize(device)
        peak = max(0, torch.cuda.max_memory_allocated(device) - before)
        return {"peak_bytes": peak, "matmul_ms": None}
    prof = profile(activities=[ProfilerActivity.CPU], profile_memory=True)
    with _quiet_stderr():  # kineto prints a line at each start and stop
        prof.start()
    try:
        call()
    finally:
        with _quiet_stderr():
            prof.stop()
    events = [
        (event.start_ns(), event.nbytes())
        for event in prof.profiler.kineto_results.events()
        if event.name() == "[memory]" and event.device_type() == torch.autograd.DeviceType.CPU
    ]
    running = peak = 0
    for _, nbytes in sorted(events):
        running += nbytes
        peak = max(peak, running)
    matmul_us = sum(e.self_cpu_time_total for e in prof.key_averages() if e.key in MATMUL_OPS)
    return {"peak_bytes": peak, "matmul_ms": matmul_us / 1000.0}


@contextlib.contextmanager
def _quiet_stderr() -> Iterator[None]:
    """Sends what C++ code writes to the stderr file descriptor to ``/dev/null``."""
    sys.stderr.flush()
    saved = os.dup(2)
    with open(os.devnull, "w") as devnull:
        os.dup2(devnull.fileno(), 2)
    try:
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def machine_info(device: torch.device | str = "cpu") -> dict[str, Any]:
    """What the figures were measured on: versions, device, torch threads, and the CPU
    (``cpu_name``) on every device: small GPU calls are mostly the host's Python and launch
    overhead."""
    import tensordict
    import torchrl

    device = torch.device(device)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else _cpu_name()
    return {
        "device": str(device),
        "device_name": name,
        "cpu_name": _cpu_name(),
        "torch_threads": torch.get_num_threads(),
        "cpu_count": _cpu_count(),
        "torch": torch.__version__,
        "torchrl": torchrl.__version__,
        "tensordict": tensordict.__version__,
        "python": platform.python_version(),
        "memory_method": MEMORY_METHOD["cuda" if device.type == "cuda" else "cpu"],
    }


def device_label(machine: dict[str, Any]) -> str:
    """The device of :func:`machine_info` as a header names it: the CPU, or the GPU with its
    host's CPU.

    Examples:
        >>> device_label({"device_name": "NVIDIA H100", "cpu_name": "AMD EPYC"})
        'NVIDIA H100 (host CPU: AMD EPYC)'
        >>> device_label({"device_name": "AMD EPYC", "cpu_name": "AMD EPYC"})
        'AMD EPYC'
    """
    name, cpu = machine["device_name"], machine.get("cpu_name")
    return name if cpu in (None, name) else f"{name} (host CPU: {cpu})"


def _cpu_count() -> int:
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def _cpu_name() -> str:
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()
