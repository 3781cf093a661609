"""Sharded rollouts and losses (the rollout's, and the tuning loss's value and gradient)
equal unsharded ones on 2 forced host devices.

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
    from flexjax.presets import PAPER_RATIOS
    from flexjax.plant import PlantState
    from flexjax.rollout import record_cost, rollout_batch

    assert len(jax.devices()) == 2, jax.devices()
    mesh = Mesh(np.array(jax.devices()), ("batch",))
    params = fj.PlantParams()
    c = fj.model_constants(params)
    sc = fj.sample_motion(fj.PaperCircle(n_rev=1, rest=0.02), params.geometry, params.dt, 1)
    drive = fj.rigid_drive(sc, c)
    rng = np.random.default_rng(0)
    state = PlantState(q=jnp.zeros((6, 3, 5)), q_dot=jnp.asarray(rng.normal(0, 1e-3, (6, 3, 5))))
    gains = emc_gains(c, jnp.asarray(PAPER_RATIOS), weighting=3.39e-3)
    many = jax.tree.map(lambda x: jnp.stack([x * (1 + 0.1 * k) for k in range(6)]), gains)

    def run(mesh_, g):
        out = rollout_batch(c, drive, modal_feedback, g, None, state, in_axes={"initial_state": 0, "controller_params": 0}, mesh=mesh_)
        return out.recorded.q, out.state.q_dot

    def loss(x, mesh_):
        g = many.replace(g_v=many.g_v * x)
        out = rollout_batch(c, drive, modal_feedback, g, None, state, record_cost, in_axes={"initial_state": 0, "controller_params": 0}, mesh=mesh_)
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
    # A shared controller state and a default (rest) initial state: the scan carry starts
    # the same for every member, yet varies along the mesh axis after the first sample.
    from tests.flexjax.test_rollout import HELD_TWICE
    held0 = (jnp.asarray(0), jnp.zeros((3, 3)))
    held = [
        jax.jit(lambda g: rollout_batch(c, drive, HELD_TWICE, g, held0, None, in_axes={"controller_params": 0}, mesh=m).recorded.q)(many)
        for m in (mesh, None)
    ]
    np.testing.assert_allclose(np.asarray(held[0]), np.asarray(held[1]), rtol=1e-12, atol=1e-20)
    try:
        rollout_batch(c, drive, modal_feedback, gains, None, jax.tree.map(lambda x: x[:5], state), mesh=mesh)
    except ValueError as error:
        assert "multiple" in str(error), error
    else:
        raise AssertionError("a batch of 5 on 2 devices must be refused")
    print("OK", float(la), float(ga))
    """
)


TUNING_SCRIPT = textwrap.dedent(
    """
    import jax, jax.numpy as jnp, numpy as np
    jax.config.update("jax_enable_x64", True)
    import jax.flatten_util
    from jax.sharding import Mesh
    import flexjax as fj
    from flexjax.control.emc import emc_gains
    from flexjax.presets import PAPER_RATIOS, SIMULATION_WEIGHTING
    from flexjax.randomize import DRAWN_LEAVES, draw_many
    from flexjax.tuning import (
        EMCTuning, InitialDisturbance, RobustBatch, build_batch, make_loss, shard_batch,
    )

    assert len(jax.devices()) == 2, jax.devices()
    mesh = Mesh(np.array(jax.devices()), ("batch",))
    one = Mesh(np.array(jax.devices()[:1]), ("batch",))
    params = fj.PlantParams()
    c = fj.model_constants(params)
    home = np.asarray(fj.geometry.HOME_POSE)
    end = jnp.asarray(home + np.array([0.01, -0.008, 0.0]))
    trajectories = [
        fj.PointToPoint(start=jnp.asarray(home), end=end, move_time=0.01, rest=0.01),
        fj.RandomSmooth.sample(jax.random.key(1), motion_time=0.015, t_window=0.005, rest=0.005),
    ]
    plants = draw_many(jax.random.key(2), c, 2)
    draws, _ = build_batch(params.geometry, c, trajectories, plants, 3, 0.02, InitialDisturbance(0.5))  # B = 4
    drive = jax.tree.map(lambda x: x[0], draws.drive)
    shared = RobustBatch(  # one replicated drive
        constants=draws.constants, drive=drive, initial_state=draws.initial_state,
        shared_drive=True,
    )
    emc = emc_gains(c, jnp.asarray(PAPER_RATIOS), weighting=SIMULATION_WEIGHTING)
    tuning = EMCTuning()
    x = jax.tree.map(lambda v: v + 0.7, tuning.init(emc))
    flat = lambda tree: np.asarray(jax.flatten_util.ravel_pytree(tree)[0])

    def value_and_grad(batch, mesh_, checkpoint):
        loss = make_loss(tuning, emc, checkpoint_every=checkpoint, mesh=mesh_)
        value, grad = jax.jit(jax.value_and_grad(loss))(x, batch)
        return float(value), flat(grad)

    worst, refs = [0.0, 0.0], []
    for batch, placed, checkpoint in ((draws, draws, 10), (shared, shard_batch(shared, mesh), None)):
        refs.append(ref := value_and_grad(batch, None, checkpoint))
        got = value_and_grad(placed, mesh, checkpoint)
        assert np.all(ref[1] != 0), ref
        np.testing.assert_allclose(got[0], ref[0], rtol=1e-12)
        np.testing.assert_allclose(got[1], ref[1], rtol=1e-12, atol=0)
        worst[0] = max(worst[0], abs(got[0] - ref[0]) / abs(ref[0]))
        worst[1] = max(worst[1], float(np.max(np.abs(got[1] - ref[1]) / np.abs(ref[1]))))
    # The per-member losses come back split over the batch axis.
    losses = jax.jit(lambda g, b: fj.tuning.rollout_losses(g, b, mesh=mesh))(emc, draws)
    assert losses.sharding.spec == jax.sharding.PartitionSpec("batch"), losses.sharding
    # A one-device mesh is the unsharded computation.
    ref, got = refs[0], value_and_grad(draws, one, 10)
    np.testing.assert_allclose(got[0], ref[0], rtol=1e-14)
    np.testing.assert_allclose(got[1], ref[1], rtol=1e-14, atol=0)
    # B = 3 on 2 devices is refused, naming both numbers.
    odd = draws.replace(
        constants=draws.constants.replace(**{k: getattr(draws.constants, k)[:3] for k in DRAWN_LEAVES}),
        drive=jax.tree.map(lambda v: v[:3], draws.drive),
        initial_state=jax.tree.map(lambda v: v[:3], draws.initial_state),
    )
    for call in (lambda: make_loss(tuning, emc, mesh=mesh)(x, odd), lambda: shard_batch(odd, mesh)):
        try:
            call()
        except ValueError as error:
            assert "batch size 3" in str(error) and "2 devices" in str(error), error
        else:
            raise AssertionError("a batch of 3 on 2 devices must be refused")
    print("OK", *worst, got[0] == ref[0] and bool(np.all(got[1] == ref[1])))
    """
)


def _run_on_two_devices(script: str) -> str:
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    run = subprocess.run(
        [sys.executable, "-c", script],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, run.stdout + run.stderr
    assert run.stdout.startswith("OK"), run.stdout
    return run.stdout


def test_sharded_rollout_and_loss_equal_unsharded():
    _run_on_two_devices(SCRIPT)


def test_sharded_tuning_loss_and_gradient_equal_unsharded():
    """`batch_loss` with a 2-device mesh (plant-draw batches with only the drawn leaves
    batched, and fully batched constants with one replicated drive): value and gradient
    w.r.t. the replicated gains within 1e−12 of the unsharded ones (measured ~1e−15); a
    one-device mesh gives the unsharded numbers; B not a multiple of 2 is refused."""
    _run_on_two_devices(TUNING_SCRIPT)
