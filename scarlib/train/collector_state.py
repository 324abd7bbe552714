"""The one place that reads TorchRL collector internals for bit-identical resume.

A ``Collector`` keeps the observation that its next batch starts from in a private ``_carrier`` TensorDict;
its public ``state_dict`` holds the policy and env transforms but not that observation. Resuming without it
would restart every environment mid-episode from a fresh reset and diverge. This adapter saves and restores
it, and fails loudly (naming the TorchRL version) if TorchRL's internals move, instead of silently skipping it.
"""

from __future__ import annotations

from tensordict import TensorDictBase
from torchrl.collectors import Collector

_CARRIER = "_carrier"


class CollectorStateError(RuntimeError):
    """TorchRL's collector no longer keeps its pending observation where this adapter expects it."""


def _carrier(collector: Collector) -> TensorDictBase:
    carrier = getattr(collector, _CARRIER, None)
    if not isinstance(carrier, TensorDictBase):
        import torchrl

        raise CollectorStateError(
            f"torchrl {torchrl.__version__}: {type(collector).__name__} has no TensorDict '{_CARRIER}' (found "
            f"{type(carrier).__name__}); scarlib's resume adapter (scarlib/train/collector_state.py) needs "
            "updating for this TorchRL version"
        )
    return carrier


def pending_observation(collector: Collector) -> TensorDictBase:
    """A copy of the observation the collector's next batch starts from.

    Example::

        state["carrier"] = pending_observation(collector)
    """
    return _carrier(collector).clone()


def restore_pending_observation(collector: Collector, carrier: TensorDictBase) -> None:
    """Make the collector's next batch start from ``carrier`` (what :func:`pending_observation` returned)."""
    _carrier(collector).update(carrier)
