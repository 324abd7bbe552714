"""Observability: metric sinks, MCAP recordings of swarm episodes (and their live view), renders and progress."""

from scarlib.logging.live import LiveView
from scarlib.logging.mcap_recorder import McapRecorder, Recording, read_recording, recording_summary
from scarlib.logging.progress import Progress
from scarlib.logging.render import render_gif, render_png, render_recording
from scarlib.logging.sinks import CSVSink, MetricSink, TensorboardSink, make_sinks

__all__ = [
    "CSVSink",
    "LiveView",
    "McapRecorder",
    "MetricSink",
    "Progress",
    "Recording",
    "TensorboardSink",
    "make_sinks",
    "read_recording",
    "recording_summary",
    "render_gif",
    "render_png",
    "render_recording",
]
