"""Hydra configs of ``scarlib-eval``, ``scarlib-report`` and ``scarlib-bench`` (YAML over the schemas in
:mod:`scarlib.config.schema`), kept apart from training's config groups so that their keys (``task``, ``mode``,
...) are plain options, not group choices."""
