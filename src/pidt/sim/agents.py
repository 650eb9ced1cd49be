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

    Lateral: aim at the logged path a lookahead distance
    L = max(min_lookahead_m, v * lookahead_s) ahead, i.e. turn the log's next
    heading by -atan(e_y / L).  Longitudinal: aim at the log's next speed
    minus e_x / time_constant_s, so an along-track offset e_x decays with
    that time constant."""

    lookahead_s: float = 1.5
    min_lookahead_m: float = 3.0
    time_constant_s: float = 2.0


def tracking_action(now: Kinematics, ref: Kinematics, ref_next: Kinematics,
                    dynamics: BicycleModel = BicycleModel(), p: TrackingParams = TrackingParams(),
                    offset=None):
    """A corrective bicycle action [..., 2] (unclipped) and valid [...]: from
    the state `now` back toward the logged path, for objects whose logged
    state at t is `ref` and at t+1 `ref_next`.

    It is the paper's inverse kinematics (the bicycle inverse from `now` to
    the log's next state) toward a corrected next state: the log's next
    heading turned by -atan2(e_y, L) and its next speed lowered by
    e_x / time_constant_s, with (e_x, e_y) the offset from the log at t in
    the log's frame.  On the log (zero offset) it is exactly the log-inverse
    expert's action; off it, it returns to the log instead of running
    parallel to it (the labels DART-style recovery data need).

    offset [..., 2] (lateral m, speed m/s), optional: track the log shifted
    that far to its left and driven that much faster instead (the perturbed
    target of noisy data collection, pidt.expert)."""
    c, s = jnp.cos(ref.yaw), jnp.sin(ref.yaw)
    dx, dy = now.x - ref.x, now.y - ref.y
    e_x, e_y = c * dx + s * dy, -s * dx + c * dy
    dv = 0.0
    if offset is not None:
        e_y, dv = e_y - offset[..., 0], offset[..., 1]
    look = jnp.maximum(p.min_lookahead_m, now.speed * p.lookahead_s)
    turn = -jnp.arctan2(e_y, look)
    v_target = jnp.maximum(ref_next.speed + dv - e_x / p.time_constant_s, 0.0)
    heading = jnp.arctan2(ref_next.vel_y, ref_next.vel_x) + turn
    target = ref_next.replace(yaw=wrap_angle(ref_next.yaw + turn),
                              vel_x=v_target * jnp.cos(heading), vel_y=v_target * jnp.sin(heading))
    return dynamics.inverse_raw(now, target)


def place_reference(log, now: Kinematics, t, window: int):
    """(ref, ref_next) [T, O]: for each object's state `now` [T, O] at control
    step t [T], the logged state nearest to its position among the valid log
    steps within `window` steps of t (the first of equals: where a standing log
    arrived), and the logged state one step after that one.

    tracking_action toward these is a correction back to the logged path at the
    log's speed *there* (rollout.tracking.label_reference place): what the
    policy's observation (route ahead, no timing) determines, unlike the log's
    state at time t, which a copy running early or late has left behind."""
    steps = log.x.shape[-1]
    k = jnp.arange(steps)
    d2 = (log.x[None] - now.x[..., None]) ** 2 + (log.y[None] - now.y[..., None]) ** 2  # [T, O, S]
    near = (jnp.abs(k[None, :] - t[:, None]) <= window)[:, None, :] & log.valid[None]
    idx = jnp.argmin(jnp.where(near, d2, jnp.inf), axis=-1)  # [T, O]
    found = near.any(-1)  # a valid logged step within the window
    take = lambda a, i: jnp.take_along_axis(a[None], i[..., None], -1)[..., 0]  # log [O, S] at i [T, O]  # noqa: E731
    nxt = jnp.minimum(idx + 1, steps - 1)
    nxt = jnp.where(take(log.valid, nxt), nxt, idx)  # past the log's last valid step: hold it

    def at(i):
        return Kinematics(take(log.x, i), take(log.y, i), take(log.yaw, i), take(log.vel_x, i),
                          take(log.vel_y, i), take(log.valid, i) & found & now.valid)

    return at(idx), at(nxt)


def tracking_output(state: SimState, dynamics=BicycleModel(), p: TrackingParams = TrackingParams(),
                    controlled=None, offset=None) -> AgentOutput:
    """The tracking expert at the current sim state; `offset` [O, 2] (or
    None) perturbs the path it tracks (tracking_action)."""
    controlled = sdc_mask(state) if controlled is None else controlled
    t = state.timestep
    ref = kinematics_at(state.log_trajectory, t)
    ref_next = kinematics_at(state.log_trajectory, jnp.minimum(t + 1, state.num_steps - 1))
    action, valid = tracking_action(state.current, ref, ref_next, dynamics, p, offset)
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
    k_max = p.lookahead_points + 1
    corners = geometry.box_corners(cur.x, cur.y, cur.yaw, length, width)
    prep = geometry.lookahead_prepare(corners, cur.yaw)
    pair_ok = cur.valid[:, None] & cur.valid[None, :] & ~jnp.eye(num, dtype=bool)
    # Each pair's first overlapping copy in one pass (not one pass per copy).
    first_pair = jnp.where(pair_ok, geometry.lookahead_first_hit(prep, spacing, k_max), float(k_max))  # [i, j]
    first_f = first_pair.min(axis=-1)
    has_leader = first_f < k_max
    first = jnp.minimum(first_f, k_max - 1).astype(jnp.int32)  # [i]
    lead_dist = jnp.where(first == 0, 0.1, first.astype(jnp.float32) * spacing)
    # The slowest of the objects the first overlapping copy hits.
    lead_speed = jnp.min(jnp.where(first_pair == first_f[:, None], speed[None, :], jnp.inf), axis=-1)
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
