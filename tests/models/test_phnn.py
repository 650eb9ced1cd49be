
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from pidt.models.phnn import PHNN, PhnnConfig, motion_to_action
from pidt.models.phnn import phnn_loss as _phnn_loss

phnn_loss = nnx.jit(_phnn_loss)

jax.config.update("jax_enable_x64", False)


def _phnn(**kw):
    return PHNN(PhnnConfig(**kw), rngs=nnx.Rngs(0))


def _kinetic(p, m):
    return jnp.sum(p * p, -1) / (2 * m)


def _run(phnn, speed, action, steps):
    state = phnn.initial_state(jnp.asarray(speed))

    def body(s, _):
        s = phnn.integrate_step(s, jnp.asarray(action))
        return s, s

    _, traj = jax.lax.scan(body, state, None, length=steps)
    return state, traj


@pytest.mark.parametrize("integrator", ["rk4", "leapfrog"])
def test_zero_force_conserves_the_kinetic_hamiltonian(integrator):
    phnn = _phnn(mass=1500.0, integrator=integrator)  # zero-initialised correction: H = p^2/2m
    q0, p0 = jnp.array([[1.0, -2.0]]), jnp.array([[1500.0 * 8.0, 1500.0 * -3.0]])
    np.testing.assert_allclose(phnn.hamiltonian(q0, p0), _kinetic(p0, 1500.0), rtol=1e-6)
    _, (q, p, _) = _run(phnn, jnp.array([8.0]), jnp.array([[0.0, 0.0]]), 80)
    e = _kinetic(p, 1500.0)[:, 0]
    np.testing.assert_allclose(e, 1500.0 * 8.0**2 / 2, rtol=1e-5)
    np.testing.assert_allclose(q[-1, 0], [8.0 * 8.0, 0.0], rtol=1e-5, atol=1e-4)  # straight line


def test_lateral_force_turns_without_changing_energy():
    # Curvature alone: the force is perpendicular to the velocity, so no work.
    phnn = _phnn()
    v, kappa = 10.0, 0.05
    _, (q, p, psi) = _run(phnn, jnp.array([v]), jnp.array([[0.0, kappa]]), 80)
    e = _kinetic(p, 1.0)[:, 0]
    np.testing.assert_allclose(e, v**2 / 2, rtol=1e-5)
    np.testing.assert_allclose(psi[-1, 0], kappa * v * 8.0, rtol=1e-4)  # yaw rate kappa v
    radius = 1 / kappa  # on the circle through the origin with centre (0, R)
    np.testing.assert_allclose(jnp.hypot(q[:, 0, 0], q[:, 0, 1] - radius), radius, rtol=1e-4)
    # The velocity follows the heading.
    diff = jnp.arctan2(p[:, 0, 1], p[:, 0, 0]) - psi[:, 0]
    np.testing.assert_allclose(jnp.angle(jnp.exp(1j * diff)), 0.0, atol=1e-4)


@pytest.mark.parametrize("integrator", ["rk4", "leapfrog"])
def test_longitudinal_force_reproduces_constant_acceleration(integrator):
    phnn = _phnn(integrator=integrator, horizon=80)
    v0 = np.array([5.0, 12.0])
    a = np.array([0.5, -0.1])
    q, v, psi = phnn.rollout(jnp.asarray(v0), jnp.stack([jnp.asarray(a), jnp.zeros(2)], -1))
    t = np.arange(1, 81) * 0.1
    np.testing.assert_allclose(q[..., 0], v0[:, None] * t + 0.5 * a[:, None] * t**2, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(q[..., 1], 0.0, atol=1e-5)
    np.testing.assert_allclose(v[..., 0], v0[:, None] + a[:, None] * t, rtol=1e-5)


def test_refinement_is_the_identity_at_initialisation_and_learnable():
    phnn = _phnn()
    speed = jnp.array([4.0, 10.0, 15.0])
    action = jnp.array([[1.0, 0.02], [-2.0, -0.05], [0.0, 0.1]])
    np.testing.assert_allclose(phnn.refine_action(speed, action), action, atol=2e-4)
    # A non-zero correction moves the refined action; it stays bounded.
    phnn.out.kernel[...] = jnp.ones_like(phnn.out.kernel[...])
    assert float(jnp.abs(phnn.refine_action(speed, action) - action).max()) > 1e-3
    q, p = jnp.zeros((3, 2)), jnp.stack([speed, jnp.zeros(3)], -1)
    gap = jnp.abs(phnn.hamiltonian(q, p) - _kinetic(p, 1.0))
    assert float(gap.max()) <= 0.1 * 100.0 + 1e-4 and float(gap.max()) > 0


def test_motion_to_action_inverts_the_bicycle_step():
    from pidt.sim.dynamics import BicycleModel, Kinematics

    bike = BicycleModel()
    speed = jnp.array([6.0])
    now = Kinematics(jnp.zeros(1), jnp.zeros(1), jnp.zeros(1), speed, jnp.zeros(1), jnp.ones(1, bool))
    nxt = bike.forward(now, jnp.array([[1.5, 0.04]]), jnp.ones(1, bool))
    act = motion_to_action(speed, jnp.stack([nxt.x, nxt.y], -1), jnp.stack([nxt.vel_x, nxt.vel_y], -1),
                           nxt.yaw)
    np.testing.assert_allclose(act, [[1.5, 0.04]], atol=1e-4)


def test_phnn_loss_is_zero_on_consistent_futures_and_masks():
    phnn = _phnn(horizon=3)
    speed = jnp.full((2, 4), 7.0)
    action = jnp.zeros((2, 4, 2)).at[..., 0].set(1.0)
    t = jnp.arange(1, 4) * 0.1
    fut = jnp.stack([jnp.broadcast_to(7.0 * t + 0.5 * t**2, (2, 4, 3)), jnp.zeros((2, 4, 3))], -1)
    ones = jnp.ones((2, 4, 3), bool)
    step_mask = jnp.ones((2, 4), bool)
    assert float(phnn_loss(phnn, speed, action, fut, ones, step_mask)) < 1e-8
    bad = fut.at[0, 0, 2, 0].add(3.0)
    np.testing.assert_allclose(phnn_loss(phnn, speed, action, bad, ones, step_mask), 9.0 / 24, rtol=1e-4)
    assert float(phnn_loss(phnn, speed, action, bad, ones.at[0, 0, 2].set(False), step_mask)) < 1e-8
    assert float(phnn_loss(phnn, speed, action, bad, ones, step_mask.at[0, 0].set(False))) < 1e-8
    # Differentiable in the action (joint training reaches the DT).
    g = jax.grad(lambda a: _phnn_loss(phnn, speed, a, bad, ones, step_mask))(action)
    assert float(jnp.abs(g).max()) > 0
