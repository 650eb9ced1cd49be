"""Port-Hamiltonian refinement network (paper eqs. 6-7).

State, in the SDC frame at the current step: planar position q, momentum
p = m v, and the heading psi (the paper leaves the state open; the heading is
needed to say where the engine force points).

  H_theta(q, p) = |p|^2 / 2m  +  c m V^2 tanh(f_theta(q / 50 m, p / (m V)))

with V = 10 m/s and c = `correction_scale`: kinetic energy plus a learned
correction bounded by c m V^2, whose output layer starts at zero, so at
initialisation H is exactly the kinetic energy and the network starts from
plain Newtonian motion.

  q' = dH/dp,   p' = -dH/dq + Q_nc,   psi' = kappa (e(psi) . q')

Q_nc = m a_vec, the force the DT's action (a, kappa) implies: longitudinal
m a e(psi) (engine / brake) plus the lateral m kappa v_long^2 n(psi) that
turns the velocity with the heading (it does no work).  The action is held
for the whole horizon.  Integrated with RK4 (or leapfrog) in steps of dt.

The refined state after one step (position, velocity dH/dp, heading) becomes
an action through the bicycle inverse (`refine_action`); `phnn_loss` fits
the F integrated positions to the episode's own future positions
(pidt.obs.future_positions: where the rollout went, not the WOMD log).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import nnx

from pidt.models.encoder import POSITION_SCALE
from pidt.sim.dynamics import BicycleModel, Kinematics

VELOCITY_SCALE = 10.0  # m/s, V above


@dataclasses.dataclass(frozen=True)
class PhnnConfig:
    horizon: int = 5
    dt: float = 0.1
    integrator: str = "rk4"  # or "leapfrog"
    hidden: int = 64
    correction_scale: float = 0.1
    mass: float = 1.0


def phnn_config_from_params(phnn) -> PhnnConfig:
    return PhnnConfig(horizon=phnn.horizon, dt=phnn.dt, integrator=phnn.integrator,
                      hidden=phnn.hidden, correction_scale=phnn.correction_scale,
                      mass=phnn.mass)


def heading(psi):
    return jnp.stack([jnp.cos(psi), jnp.sin(psi)], -1)


def normal(psi):
    return jnp.stack([-jnp.sin(psi), jnp.cos(psi)], -1)


class PHNN(nnx.Module):
    def __init__(self, cfg: PhnnConfig = PhnnConfig(), *, rngs: nnx.Rngs):
        self.cfg = cfg
        self.fc1 = nnx.Linear(4, cfg.hidden, rngs=rngs)
        self.fc2 = nnx.Linear(cfg.hidden, cfg.hidden, rngs=rngs)
        # Zero output layer: H = kinetic energy at initialisation.
        self.out = nnx.Linear(cfg.hidden, 1, kernel_init=nnx.initializers.zeros, rngs=rngs)

    # -- energy and vector field -----------------------------------------

    def hamiltonian(self, q, p):
        """H [...] for q, p [..., 2] (tanh MLP: smooth, so dH is well defined)."""
        m = self.cfg.mass
        kinetic = jnp.sum(p * p, -1) / (2 * m)
        x = jnp.concatenate([q / POSITION_SCALE, p / (m * VELOCITY_SCALE)], -1)
        f = self.out(jnp.tanh(self.fc2(jnp.tanh(self.fc1(x)))))[..., 0]
        return kinetic + self.cfg.correction_scale * m * VELOCITY_SCALE**2 * jnp.tanh(f)

    def energy_gradients(self, q, p):
        """(dH/dq, dH/dp); H of different batch entries is independent, so the
        gradient of the sum is the per-entry gradient."""
        return jax.grad(lambda q, p: jnp.sum(self.hamiltonian(q, p)), argnums=(0, 1))(q, p)

    def force(self, psi, qdot, action):
        """Q_nc = m (a e(psi) + kappa v_long^2 n(psi)) for action [..., 2]."""
        a, kappa = action[..., 0], action[..., 1]
        v_long = jnp.sum(heading(psi) * qdot, -1)
        m = self.cfg.mass
        return m * (a[..., None] * heading(psi) + (kappa * v_long**2)[..., None] * normal(psi))

    def vector_field(self, state, action):
        q, p, psi = state
        dq_h, dp_h = self.energy_gradients(q, p)
        qdot = dp_h
        pdot = -dq_h + self.force(psi, qdot, action)
        psidot = action[..., 1] * jnp.sum(heading(psi) * qdot, -1)
        return qdot, pdot, psidot

    # -- integration -----------------------------------------------------

    def integrate_step(self, state, action):
        dt = self.cfg.dt
        if self.cfg.integrator == "leapfrog":
            return self._leapfrog(state, action, dt)
        f = lambda s: self.vector_field(s, action)
        add = lambda s, ds, h: jax.tree.map(lambda a, b: a + h * b, s, ds)
        k1 = f(state)
        k2 = f(add(state, k1, dt / 2))
        k3 = f(add(state, k2, dt / 2))
        k4 = f(add(state, k3, dt))
        return jax.tree.map(lambda s, a, b, c, d: s + dt / 6 * (a + 2 * b + 2 * c + d),
                            state, k1, k2, k3, k4)

    def _leapfrog(self, state, action, dt):
        # Kick-drift-kick (symplectic for the conservative part).
        q, p, psi = state
        _, pdot, _ = self.vector_field(state, action)
        p_half = p + dt / 2 * pdot
        qdot, _, psidot = self.vector_field((q, p_half, psi), action)
        q1, psi1 = q + dt * qdot, psi + dt * psidot
        _, pdot1, _ = self.vector_field((q1, p_half, psi1), action)
        return q1, p_half + dt / 2 * pdot1, psi1

    def initial_state(self, speed):
        """Vehicle at the origin of its own frame, heading +x, at `speed` [...]."""
        zeros = jnp.zeros_like(speed)
        p = self.cfg.mass * jnp.stack([speed, zeros], -1)
        return jnp.zeros(speed.shape + (2,), speed.dtype), p, zeros

    def rollout(self, speed, action, steps: int | None = None):
        """Integrates `steps` (default: horizon) steps holding `action` [..., 2].

        Returns positions [..., F, 2], velocities dH/dp [..., F, 2], headings [..., F]."""
        steps = self.cfg.horizon if steps is None else steps

        def body(state, _):
            nxt = self.integrate_step(state, action)
            qdot = self.energy_gradients(nxt[0], nxt[1])[1]
            return nxt, (nxt[0], qdot, nxt[2])

        _, (q, v, psi) = jax.lax.scan(body, self.initial_state(speed), None, length=steps)
        move = lambda a: jnp.moveaxis(a, 0, speed.ndim)
        return move(q), move(v), move(psi)

    def refine_action(self, speed, action, dynamics: BicycleModel = BicycleModel()):
        """The action [..., 2] that takes the vehicle to the PHNN's state one step ahead."""
        q, v, psi = self.rollout(speed, action, steps=1)
        return motion_to_action(speed, q[..., 0, :], v[..., 0, :], psi[..., 0], dynamics)


def motion_to_action(speed, q1, v1, psi1, dynamics: BicycleModel = BicycleModel()):
    """Bicycle inverse from (origin, heading +x, speed) to position q1,
    velocity v1 and heading psi1 one step later (SDC frame)."""
    zeros = jnp.zeros_like(speed)
    valid = jnp.ones_like(speed, bool)
    now = Kinematics(zeros, zeros, zeros, speed, zeros, valid)
    nxt = Kinematics(q1[..., 0], q1[..., 1], psi1, v1[..., 0], v1[..., 1], valid)
    return dynamics.inverse(now, nxt)[0]


def phnn_loss(phnn: PHNN, speed, action, future_xy, future_mask, step_mask):
    """Mean squared position error (m^2) of the PHNN's F-step rollout.

    speed [B, C] current SDC speed, action [B, C, 2] the DT's action,
    future_xy [B, C, F, 2] the episode's own future positions in the SDC frame, future_mask
    [B, C, F], step_mask [B, C]."""
    q, _, _ = phnn.rollout(speed, action, steps=future_xy.shape[-2])
    err = jnp.sum((q - future_xy) ** 2, -1)
    w = (future_mask & step_mask[..., None]).astype(err.dtype)
    return jnp.sum(err * w) / jnp.maximum(jnp.sum(w), 1.0)
