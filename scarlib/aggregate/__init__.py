"""Vectorized aggregate computing (field calculus) for B environments × N devices at once.

Example:
    >>> import torch
    >>> from scarlib.aggregate import run_program, sense
    >>> from scarlib.aggregate.lib import distance_to
    >>> source = {"source": torch.arange(20)[None] == 0}   # device 0 of one env is the source
    >>> run_program(lambda: distance_to(sense("source")), torch.rand(1, 20, 2), 30, sensors=source).shape
    torch.Size([1, 20])
"""

from .asynchrony import Channel, Clocks
from .engine import AggregateEngine
from .field import NbrField, NbrIndex
from .hoods import *  # noqa: F403 - the fold-hoods too
from .hoods import __all__ as _HOODS
from .primitives import *  # noqa: F403 - the primitives are the package's vocabulary
from .primitives import __all__ as _PRIMITIVES
from .run import run_program
from .topology import Topology, knn, radius

__all__ = [
    "AggregateEngine",
    "Channel",
    "Clocks",
    "NbrField",
    "NbrIndex",
    "Topology",
    "knn",
    "radius",
    "run_program",
    *_PRIMITIVES,
    *_HOODS,
]
