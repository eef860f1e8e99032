"""Scenes and the rollout seam: a scene file is loaded and validated, ``prepare`` builds what the
scene contains (body frames, cloth models, collision proxies, dt), ``rollout`` steps it, and the
per-frame health metrics are measured."""
