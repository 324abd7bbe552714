"""Learning algorithms behind one interface (installed as ``scarlib.algorithms``)."""

from scarlib.algorithms.base import Algorithm, EnvInfo

__all__ = ["Algorithm", "EnvInfo"]
