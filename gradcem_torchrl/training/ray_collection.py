"""Collection on a Ray cluster: TorchRL's :class:`~torchrl.collectors.distributed.RayCollector`.

Imported only for ``collect.collector = "ray"`` (``pip install -e ".[ray]"``). Each worker is
a Ray actor running a :class:`~torchrl.collectors.Collector` over its
:class:`~gradcem_torchrl.training.collection.WorkerEnvs`; batches come one actor at a time
(first ready, first served, as with ``multiasync``), and the learner's weights reach the
actors only through ``update_policy_weights_()``, which the training loop calls after every
round of updates.

Where the cluster is: with ``RAY_ADDRESS`` set (e.g. ``ray://head:10001`` or
``head:6379``), the run joins that cluster; without it, it starts a private local one with
one CPU per worker. A worker that dies (its env raising, its process killed) makes the
collector raise ``ray.exceptions.ActorDiedError`` naming the actor; TorchRL does not
restart it, and the run resumes from its last checkpoint with ``--resume``.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

import torch
from torchrl.envs import EnvBase

__all__ = ["RAY_ADDRESS", "build_ray_collector", "ray_init_config"]

RAY_ADDRESS = "RAY_ADDRESS"
"""The environment variable naming the cluster to join (Ray's own)."""


def ray_init_config(workers: int) -> dict[str, Any] | None:
    """``ray.init`` arguments: ``None`` to join the cluster of ``RAY_ADDRESS`` (Ray reads it
    itself), else a private local cluster with one CPU per worker."""
    if os.environ.get(RAY_ADDRESS):
        return None
    return {"address": "local", "num_cpus": workers, "include_dashboard": False}


def build_ray_collector(
    envs: list[Callable[[], EnvBase]], policy: torch.nn.Module, common: dict[str, Any]
):
    """An :class:`ObjectStoreRayCollector` with one actor (one CPU) per entry of ``envs``,
    asynchronous, over the collector arguments ``common``.

    Raises:
        ImportError: Ray is not installed (with the command that installs it).
    """
    try:
        import ray  # noqa: F401  (TorchRL imports it lazily: fail here, clearly)
    except ImportError as error:
        raise ImportError(
            "collect.collector='ray' needs Ray: pip install -e \".[ray]\" (or pip install "
            "'ray>=2.60,<3')."
        ) from error
    return _object_store_collector_class()(
        envs,
        policy,
        num_collectors=len(envs),
        sync=False,
        ray_init_config=ray_init_config(len(envs)),
        remote_configs={"num_cpus": 1},
        # No torch.distributed group: the weights travel through the object store.
        weight_sync_schemes={},
        **common,
    )


def _object_store_collector_class():
    from torchrl.collectors.distributed import RayCollector

    class ObjectStoreRayCollector(RayCollector):
        """A :class:`~torchrl.collectors.distributed.RayCollector` whose
        :meth:`update_policy_weights_` puts the learner's weights into Ray's object store
        once and hands them to every actor.

        The default (``RayWeightSyncScheme``) broadcasts through a ``torch.distributed``
        gloo group whose rendezvous timed out on this 2-core machine (actors never joined
        in 60 s, with TorchRL's own scripts too). Here each actor's update is a task queued
        before its next batch, so a batch asked for after the call is planned with the new
        weights (a batch already under way keeps the old ones). The call does not wait for
        the actors; it reports a failed update of the previous call.
        """

        def update_policy_weights_(self, policy_or_weights=None, **kwargs) -> None:
            import ray

            if kwargs or policy_or_weights is not None:
                raise TypeError(
                    "ObjectStoreRayCollector sends the weights of the policy it was built "
                    "with: call update_policy_weights_() without arguments."
                )
            # The previous round reached every actor (or its error is raised here).
            ray.get(getattr(self, "_weights_sent", []))
            weights = ray.put(self.policy_weights.cpu())
            self._weights_sent = [
                actor.update_policy_weights_.remote(weights) for actor in self.remote_collectors
            ]

    return ObjectStoreRayCollector
