"""A pure-JAX driving simulator with Waymax's semantics (docs/sim.md)."""

from pidt.sim.agents import (  # noqa: F401
    Actor, AgentOutput, IDMParams, combine, constant_velocity_actor, expert_actor, idm_actor,
    idm_controlled_mask, log_playback_actor,
)
from pidt.sim.dynamics import BicycleModel, DeltaGlobal, DeltaLocal, Kinematics, make_dynamics  # noqa: F401
from pidt.sim.metrics import MetricResult, all_metrics  # noqa: F401
from pidt.sim.rollout import RolloutOutput, rollout  # noqa: F401
from pidt.sim.state import SimState, count_road_edges, log_state, reset, step  # noqa: F401
