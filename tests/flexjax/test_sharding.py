"""Sharded rollouts and losses equal unsharded ones on 2 forced host devices.

JAX fixes its device count at start-up, so the check runs in a fresh interpreter with
XLA_FLAGS=--xla_force_host_platform_device_count=2.
"""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

SCRIPT = textwrap.dedent(
    """
    import jax, jax.numpy as jnp, numpy as np
    jax.config.update("jax_enable_x64", True)
    from jax.sharding import Mesh
    import flexjax as fj
    from flexjax.control import emc_gains, modal_feedback
    from flexjax.control.presets import PAPER_RATIOS
    from flexjax.objective import CostRecord
    from flexjax.plant import PlantState
    from flexjax.rollout import rollout_batch

    assert len(jax.devices()) == 2, jax.devices()
    mesh = Mesh(np.array(jax.devices()), ("batch",))
    params = fj.PlantParams()
    c = fj.model_constants(params)
    sc = fj.make_scenario(fj.PaperCircle(n_rev=1, rest=0.02), params.geometry, params.dt, 1)
    drive = fj.rigid_drive(sc, c)
    rng = np.random.default_rng(0)
    state = PlantState(q=jnp.zeros((6, 3, 5)), q_dot=jnp.asarray(rng.normal(0, 1e-3, (6, 3, 5))))
    gains = emc_gains(c, jnp.asarray(PAPER_RATIOS), weighting=3.39e-3)
    many = jax.tree.map(lambda x: jnp.stack([x * (1 + 0.1 * k) for k in range(6)]), gains)

    def run(mesh_, g):
        out = rollout_batch(c, drive, modal_feedback, g, None, state, batched=("initial_state", "controller_params"), mesh=mesh_)
        return out.recorded.q, out.state.q_dot

    def loss(x, mesh_):
        g = many.replace(g_v=many.g_v * x)
        out = rollout_batch(c, drive, modal_feedback, g, None, state, CostRecord(), batched=("initial_state", "controller_params"), mesh=mesh_)
        return jnp.mean(jnp.sum(out.recorded, axis=-1))

    a = jax.jit(lambda g: run(mesh, g))(many)
    b = jax.jit(lambda g: run(None, g))(many)
    assert "batch" in str(a[0].sharding), a[0].sharding
    for x, y in zip(a, b):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-12, atol=1e-20)
    la, ga = jax.jit(jax.value_and_grad(lambda x: loss(x, mesh)))(1.0)
    lb, gb = jax.jit(jax.value_and_grad(lambda x: loss(x, None)))(1.0)
    np.testing.assert_allclose(float(la), float(lb), rtol=1e-12)
    np.testing.assert_allclose(float(ga), float(gb), rtol=1e-10)
    try:
        rollout_batch(c, drive, modal_feedback, gains, None, jax.tree.map(lambda x: x[:5], state), mesh=mesh)
    except ValueError as error:
        assert "multiple" in str(error), error
    else:
        raise AssertionError("a batch of 5 on 2 devices must be refused")
    print("OK", float(la), float(ga))
    """
)


def test_sharded_rollout_and_loss_equal_unsharded():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    run = subprocess.run(
        [sys.executable, "-c", SCRIPT],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, run.stdout + run.stderr
    assert run.stdout.startswith("OK")
