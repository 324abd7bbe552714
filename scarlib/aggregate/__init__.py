"""Vectorized aggregate computing (field calculus) for B environments × N devices at once.

Example:
    >>> from scarlib.aggregate import run_program, sense
    >>> from scarlib.aggregate.lib import distance_to
    >>> run_program(lambda: distance_to(sense("source")), torch.rand(1, 20, 2), 30, sensors={"source": src})
"""

from .engine import AggregateEngine
from .field import NbrField, NbrIndex
from .primitives import (
    all_hood,
    any_hood,
    argmin_hood,
    branch,
    foldhood,
    max_hood,
    mean_hood,
    mid,
    min_hood,
    mux,
    nbr,
    nbr_range,
    nbr_vector,
    reify_hood,
    rep,
    sense,
    share,
    sum_hood,
)
from .run import run_program
from .topology import Topology, knn, radius

__all__ = [
    "AggregateEngine",
    "NbrField",
    "NbrIndex",
    "Topology",
    "knn",
    "radius",
    "run_program",
    "mid",
    "sense",
    "nbr",
    "rep",
    "share",
    "nbr_range",
    "nbr_vector",
    "mux",
    "branch",
    "foldhood",
    "min_hood",
    "max_hood",
    "sum_hood",
    "mean_hood",
    "any_hood",
    "all_hood",
    "argmin_hood",
    "reify_hood",
]
