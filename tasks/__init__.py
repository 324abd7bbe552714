"""The task library (installed as ``scarlib.tasks``): each task is one module plus one YAML file."""
