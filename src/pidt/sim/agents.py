"""Agents: pure functions from the simulator state to the next controllable
fields of the objects they control.

An Actor is a pair of pure functions, `init(state) -> carry` and
`step(state, carry) -> (AgentOutput, carry)`, so that stateful policies (a
Decision Transformer's context) and stateless agents share one interface.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

import jax.numpy as jnp
from flax import struct

from pidt.sim import geometry
from pidt.sim.geometry import wrap_angle
from pidt.sim.dynamics import DT, BicycleModel, Kinematics, kinematics_at
from pidt.sim.state import SimState


@struct.dataclass
class AgentOutput:
    update: Kinematics  # [O] next controllable fields
    controlled: jnp.ndarray  # [O] bool: which objects this agent drives
    action: jnp.ndarray  # [O, A] the dynamics action (zeros where not applicable)
    action_valid: jnp.ndarray  # [O] bool


class Actor(NamedTuple):
    init: Callable[[SimState], Any]
    step: Callable[[SimState, Any], tuple[AgentOutput, Any]]


def stateless(fn: Callable[[SimState], AgentOutput]) -> Actor:
    return Actor(init=lambda state: (), step=lambda state, carry: (fn(state), carry))


def combine(*actors: Actor) -> Actor:
    """Runs all actors; a later actor wins where two control the same object."""

    def init(state):
        return tuple(a.init(state) for a in actors)

    def step(state, carry):
        outs, carries = [], []
        for actor, c in zip(actors, carry):
            out, c = actor.step(state, c)
            outs.append(out)
            carries.append(c)
        merged = outs[0]
        for out in outs[1:]:
            pick = lambda mine, theirs: jnp.where(
                out.controlled.reshape(out.controlled.shape + (1,) * (mine.ndim - 1)), mine, theirs)
            width = max(merged.action.shape[-1], out.action.shape[-1])
            pad = lambda a: jnp.pad(a, [(0, 0)] * (a.ndim - 1) + [(0, width - a.shape[-1])])
            merged = AgentOutput(
                update=Kinematics(*(pick(getattr(out.update, f), getattr(merged.update, f))
                                    for f in ("x", "y", "yaw", "vel_x", "vel_y", "valid"))),
                controlled=merged.controlled | out.controlled,
                action=pick(pad(out.action), pad(merged.action)),
                action_valid=pick(out.action_valid, merged.action_valid),
            )
        return merged, tuple(carries)

    return Actor(init, step)


def sdc_mask(state: SimState):
    return state.object_metadata.is_sdc


def dynamics_output(state: SimState, dynamics, action, action_valid, controlled) -> AgentOutput:
    """Applies a dynamics model's action to the current state."""
    update = dynamics.forward(state.current, action, action_valid)
    return AgentOutput(update, controlled, action, action_valid)


def expert_output(state: SimState, dynamics=BicycleModel(), controlled=None) -> AgentOutput:
    """The expert: the dynamics inverse from the current sim state to the log's
    next state (closed-loop tracking; position error is not corrected)."""
    controlled = sdc_mask(state) if controlled is None else controlled
    nxt = kinematics_at(state.log_trajectory, jnp.minimum(state.timestep + 1, state.num_steps - 1))
    action, valid = dynamics.inverse(state.current, nxt)
    return dynamics_output(state, dynamics, action, valid, controlled)


def expert_actor(dynamics=BicycleModel(), controlled_fn=sdc_mask) -> Actor:
    return stateless(lambda s: expert_output(s, dynamics, controlled_fn(s)))


@dataclasses.dataclass(frozen=True)
class TrackingParams:
    """Gains of the tracking expert (`tracking_action`).

    Lateral: pure pursuit of the logged path linearised about it, with a
    lookahead distance L = max(min_lookahead_m, v * lookahead_s); the error
    dynamics are then a damped oscillator with damping 1/sqrt(2) and time
    constant L / v.  Longitudinal: the log's acceleration plus a critically
    damped return to the logged position and speed at the same time step,
    with time constant `time_constant_s`."""

    lookahead_s: float = 1.0
    min_lookahead_m: float = 3.0
    time_constant_s: float = 1.0


def tracking_action(now: Kinematics, ref: Kinematics, ref_next: Kinematics,
                    dynamics: BicycleModel = BicycleModel(), p: TrackingParams = TrackingParams()):
    """A corrective bicycle action [..., 2] (unclipped) and valid [...]: from
    the state `now` back toward the logged path, for objects whose logged
    state at t is `ref` and at t+1 `ref_next`.

    Feedforward is the log's own transition (the bicycle inverse ref ->
    ref_next); feedback acts on the error in the log's frame at t: lateral
    offset e_y and heading error e_psi steer back (curvature
    -2 e_y / L^2 - 2 e_psi / L), along-track offset e_x and speed error set
    the acceleration.  On the log (zero error) this is the log-inverse
    expert's action; off it, it returns to the log instead of running
    parallel to it (what DART-style recovery data needs as labels)."""
    ff, ff_valid = dynamics.inverse_raw(ref, ref_next)
    c, s = jnp.cos(ref.yaw), jnp.sin(ref.yaw)
    dx, dy = now.x - ref.x, now.y - ref.y
    e_x, e_y = c * dx + s * dy, -s * dx + c * dy
    e_psi = wrap_angle(now.yaw - ref.yaw)
    v = now.speed
    look = jnp.maximum(p.min_lookahead_m, v * p.lookahead_s)
    curvature = ff[..., 1] - 2.0 * e_y / look**2 - 2.0 * e_psi / look
    tau = p.time_constant_s
    accel = ff[..., 0] + 2.0 / tau * (ref.speed - v) - e_x / tau**2
    accel = jnp.maximum(accel, -v / dynamics.dt)  # brake to a stop, never into reverse
    valid = now.valid & ff_valid
    action = jnp.stack([accel, curvature], -1)
    return jnp.where(valid[..., None], action, 0.0), valid


def tracking_output(state: SimState, dynamics=BicycleModel(), p: TrackingParams = TrackingParams(),
                    controlled=None, noise=None) -> AgentOutput:
    """The tracking expert at the current sim state; `noise` [O, 2] (or None)
    is added to the executed action (DART-style data collection)."""
    controlled = sdc_mask(state) if controlled is None else controlled
    t = state.timestep
    ref = kinematics_at(state.log_trajectory, t)
    ref_next = kinematics_at(state.log_trajectory, jnp.minimum(t + 1, state.num_steps - 1))
    action, valid = tracking_action(state.current, ref, ref_next, dynamics, p)
    if noise is not None:
        action = action + noise
    return dynamics_output(state, dynamics, dynamics.clip(action), valid, controlled)


def tracking_actor(dynamics=BicycleModel(), p: TrackingParams = TrackingParams(),
                   controlled_fn=sdc_mask) -> Actor:
    return stateless(lambda s: tracking_output(s, dynamics, p, controlled_fn(s)))


def log_playback_actor() -> Actor:
    """Controls nothing: every object replays its log."""

    def fn(state):
        cur = state.current
        zeros = jnp.zeros_like(cur.x)
        return AgentOutput(cur, jnp.zeros_like(cur.valid), zeros[:, None], jnp.zeros_like(cur.valid))

    return stateless(fn)


def constant_velocity_output(state: SimState, controlled) -> AgentOutput:
    """Keeps the current velocity and yaw."""
    cur = state.current
    update = cur.replace(x=cur.x + cur.vel_x * DT, y=cur.y + cur.vel_y * DT)
    zeros = jnp.zeros_like(cur.x)
    return AgentOutput(update, controlled, zeros[:, None], cur.valid)


def constant_velocity_actor(controlled_fn=sdc_mask) -> Actor:
    return stateless(lambda s: constant_velocity_output(s, controlled_fn(s)))


# ---------------------------------------------------------------------------
# IDM route policy


@dataclasses.dataclass(frozen=True)
class IDMParams:
    desired_vel: float = 30.0
    min_spacing: float = 2.0
    safe_time_headway: float = 2.0
    max_accel: float = 2.0
    max_decel: float = 4.0
    delta: float = 4.0
    lookahead_points: int = 10
    lookahead_distance: float = 10.0
    reached_end_tolerance: float = 0.05
    max_distance_from_log: float = 5.0


def idm_controlled_mask(state: SimState):
    """Objects IDM drives: every non-SDC object whose box does not overlap
    another at log step 0.  Validity is ignored on purpose (Waymax does the
    same), so objects absent at step 0, all parked at the fill position,
    overlap each other and replay the log."""
    log = state.log_trajectory
    corners = geometry.box_corners(log.x[:, 0], log.y[:, 0], log.yaw[:, 0], log.length[:, 0],
                                   log.width[:, 0])
    pairs = geometry.pairwise_overlap(corners, log.yaw[:, 0])
    pairs = pairs & ~jnp.eye(pairs.shape[0], dtype=bool)
    return ~state.object_metadata.is_sdc & ~pairs.any(axis=1)


def idm_output(state: SimState, controlled, p: IDMParams = IDMParams()) -> AgentOutput:
    cur = state.current
    num = cur.x.shape[0]
    speed = cur.speed
    t = state.timestep
    length = state.sim_trajectory.length[:, t]
    width = state.sim_trajectory.width[:, t]

    # Leader: the first of the agent's box and its 10 forward copies (1 m apart)
    # that overlaps another valid object's current box.
    spacing = p.lookahead_distance / p.lookahead_points
    distances = jnp.arange(p.lookahead_points + 1, dtype=jnp.float32) * spacing  # [K]
    corners = geometry.box_corners(cur.x, cur.y, cur.yaw, length, width)
    hits = geometry.lookahead_overlap(corners, cur.yaw, distances)  # [K, i, j]
    hits = hits & cur.valid[None, :, None] & cur.valid[None, None, :] & ~jnp.eye(num, dtype=bool)
    hit_at = hits.any(axis=-1)  # [K, i]
    has_leader = hit_at.any(axis=0)
    first = jnp.argmax(hit_at, axis=0)  # [i]
    lead_dist = jnp.where(first == 0, 0.1, distances[first])
    first_hits = jnp.take_along_axis(hits, first[None, :, None], axis=0)[0]  # [i, j]
    lead_speed = jnp.min(jnp.where(first_hits, speed[None, :], jnp.inf), axis=-1)
    lead_speed = jnp.where(has_leader, lead_speed, 0.0)

    dv = speed - lead_speed
    s_star = p.min_spacing + jnp.maximum(
        0.0, speed * p.safe_time_headway + speed * dv / (2 * jnp.sqrt(p.max_accel * p.max_decel)))
    s_star = jnp.where(has_leader, s_star, 0.0)
    s = jnp.where(has_leader, lead_dist, 1.0)
    accel = p.max_accel * (1 - (speed / p.desired_vel) ** p.delta - (s_star / s) ** 2)
    new_speed = jnp.maximum(0.0, speed + DT * accel)

    # Move along the agent's own log: advance along the current heading, snap
    # to the line through the nearest logged point along its yaw.
    travel = (new_speed + speed) / 2 * DT
    cx = cur.x + travel * jnp.cos(cur.yaw)
    cy = cur.y + travel * jnp.sin(cur.yaw)
    log = state.log_trajectory
    d = jnp.sqrt((log.x - cx[:, None]) ** 2 + (log.y - cy[:, None]) ** 2)
    d = jnp.where(log.valid, d, jnp.inf)
    near = jnp.argmin(d, axis=-1)
    take = lambda a, i: jnp.take_along_axis(a, i[:, None], axis=-1)[:, 0]
    px, py, pyaw = take(log.x, near), take(log.y, near), take(log.yaw, near)
    hx, hy = jnp.cos(pyaw), jnp.sin(pyaw)
    along = (cx - px) * hx + (cy - py) * hy
    nx, ny = px + along * hx, py + along * hy
    last = log.valid.shape[-1] - 1 - jnp.argmax(log.valid[:, ::-1], axis=-1)
    to_end = jnp.sqrt((px - take(log.x, last)) ** 2 + (py - take(log.y, last)) ** 2)
    off_log = jnp.sqrt((cx - px) ** 2 + (cy - py) ** 2)
    reached_end = (to_end < p.reached_end_tolerance) | (off_log > p.max_distance_from_log)
    vx = jnp.where(reached_end, cur.vel_x, new_speed * jnp.cos(cur.yaw))
    vy = jnp.where(reached_end, cur.vel_y, new_speed * jnp.sin(cur.yaw))

    fill = lambda a: jnp.where(cur.valid, a, -1.0)
    update = Kinematics(fill(nx), fill(ny), fill(pyaw), fill(vx), fill(vy), cur.valid)
    zeros = jnp.zeros_like(cur.x)
    return AgentOutput(update, controlled, zeros[:, None], cur.valid)


def idm_actor(p: IDMParams = IDMParams(), controlled_fn=idm_controlled_mask) -> Actor:
    """IDM route policy for the objects `controlled_fn` selects (by default the
    non-SDC objects not overlapping at step 0).  The mask is fixed at init."""

    def init(state):
        return controlled_fn(state)

    def step(state, mask):
        return idm_output(state, mask, p), mask

    return Actor(init, step)
