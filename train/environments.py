"""The Gymnasium environments package, by the name it has in this install.

A checkout has `flexjax/`, `envs/` and `train/` side by side at its top (`import envs`,
`python -m train.benchmark`). The wheel installs no generic top-level name: `envs/` is
`flexjax.envs` there and `train/` is `flexjax.train` (pyproject.toml's `package-dir`).
Inside each package the imports are relative; train/ reaches the environments through this
module only, which imports them as `flexjax.envs` when train/ itself is `flexjax.train`
(`__package__` starts with "flexjax.") and as the checkout's `envs` otherwise, so that
train/ always runs the copy of the environments that belongs to it (`envs` and
`flexjax.envs`, both importable in an editable checkout, are two copies of the same files).
Importing the package registers the Gymnasium ids.

The SB3 adapter (`envs.sb3`) is not imported here: it needs stable-baselines3, which the
harness and the scoring entry point do not. `learners/sb3.py` imports it on
`IN_FLEXJAX`, the same test.
"""

from __future__ import annotations

__all__ = ["IN_FLEXJAX", "bench", "envs", "functional"]

# True where train/ was imported as flexjax.train (an install), False as the checkout's train.
IN_FLEXJAX = __package__.startswith("flexjax.")

if IN_FLEXJAX:
    import flexjax.envs as envs
    from flexjax.envs import bench, functional
else:
    import envs
    from envs import bench, functional
