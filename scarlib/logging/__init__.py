"""Observability: metric sinks, MCAP recordings of swarm episodes, renders and progress."""

from scarlib.logging.sinks import CSVSink, MetricSink, TensorboardSink, make_sinks

__all__ = ["CSVSink", "MetricSink", "TensorboardSink", "make_sinks"]
