"""Action spaces of the baselines: what an agent outputs and how the SDC moves.

Four spaces, each a frozen (hashable) dataclass naming its dynamics model:

  bicycle           (acceleration m/s^2, curvature 1/m), clipped to the
                    bicycle bounds (sim.dynamics); pidt.sim.BicycleModel.
  bicycle_discrete  one index into the product of `accel_bins` x
                    `curvature_bins` (index = i_accel * len(curvature_bins)
                    + i_curvature); the bin centres are the actions.
  delta             (dx, dy, dyaw) per step, (dx, dy) in the SDC's own frame
                    at t; pidt.sim.DeltaLocal.  The paper's "Delta" is
                    Waymax's delta action; an agent observing in the SDC
                    frame predicts it in that frame (DeltaLocal), which
                    differs from Waymax's DeltaGlobal only by the rotation.
  delta_discrete    one index per dimension into `dx_bins`, `dy_bins`,
                    `dyaw_bins` (three categorical heads; the product would
                    have thousands of classes).

The paper gives no bins.  Ours (documented in docs/baselines.md, parameters
baselines.bins.*) are denser near zero, where the expert's actions lie
(curvature 10-90% quantiles -0.011 .. 0.009 1/m on the embedded data),
and reach the bicycle bounds for braking and sharp turns.  A discrete action
maps back to its bin exactly (`to_index(to_action(i)) == i`, tested), and a
continuous action to its nearest bin per dimension.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from pidt.sim.dynamics import BicycleModel, DeltaLocal

SPACE_NAMES = ("bicycle", "bicycle_discrete", "delta", "delta_discrete")

# Defaults of baselines.bins (pidt.config.Bins).
ACCEL_BINS = (-6.0, -2.0, -0.5, 0.0, 0.5, 2.0, 6.0)
CURVATURE_BINS = (-0.2, -0.08, -0.03, -0.01, 0.0, 0.01, 0.03, 0.08, 0.2)
DX_BINS = tuple(round(0.1 * i, 1) for i in range(31))  # 0 .. 3 m per step (0 .. 30 m/s), 1 m/s apart
DY_BINS = (-0.02, -0.005, 0.0, 0.005, 0.02)
DYAW_BINS = (-0.1, -0.04, -0.015, -0.005, 0.0, 0.005, 0.015, 0.04, 0.1)

# Continuous delta: the network's output unit per dimension (m, m, rad) and
# the bounds actions are clipped to (DeltaLocal's max_dx, max_dy, pi).
DELTA_SCALE = (1.0, 0.05, 0.05)
DELTA_BOUND = (6.0, 6.0, float(np.pi))


def _nearest(values, bins):
    """Index of the nearest bin centre (bins sorted ascending) for each value."""
    b = jnp.asarray(bins, jnp.float32)
    return jnp.argmin(jnp.abs(values[..., None] - b), axis=-1).astype(jnp.int32)


@dataclass(frozen=True)
class ActionSpace:
    name: str  # one of SPACE_NAMES
    dynamics: object  # BicycleModel | DeltaLocal
    accel_bins: tuple = ACCEL_BINS
    curvature_bins: tuple = CURVATURE_BINS
    dx_bins: tuple = DX_BINS
    dy_bins: tuple = DY_BINS
    dyaw_bins: tuple = DYAW_BINS

    def __post_init__(self):
        if self.name not in SPACE_NAMES:
            raise ValueError(f"action space {self.name!r}; allowed: {', '.join(SPACE_NAMES)}")
        for field in ("accel_bins", "curvature_bins", "dx_bins", "dy_bins", "dyaw_bins"):
            bins = getattr(self, field)
            if len(bins) < 2 or list(bins) != sorted(set(bins)):
                raise ValueError(f"baselines.bins.{field.removesuffix('_bins')}: {list(bins)}; "
                                 f"allowed: at least 2 distinct values in ascending order")

    # -- what the agent outputs ---------------------------------------------

    @property
    def discrete(self) -> bool:
        return self.name.endswith("_discrete")

    @property
    def action_dim(self) -> int:
        """Dimensions of the dynamics action (2 bicycle, 3 delta)."""
        return 2 if self.name.startswith("bicycle") else 3

    @property
    def num_actions(self) -> int:
        """bicycle_discrete: size of the product space."""
        return len(self.accel_bins) * len(self.curvature_bins)

    @property
    def head_sizes(self) -> tuple[int, ...]:
        """delta_discrete: classes per dimension."""
        return (len(self.dx_bins), len(self.dy_bins), len(self.dyaw_bins))

    @property
    def bound(self):
        """Per-dimension bound of the continuous action."""
        if self.name.startswith("bicycle"):
            return jnp.array([self.dynamics.max_accel, self.dynamics.max_steering], jnp.float32)
        return jnp.array(DELTA_BOUND, jnp.float32)

    # -- discrete <-> continuous -------------------------------------------

    def to_action(self, index):
        """Discrete choice -> dynamics action [..., action_dim].

        bicycle_discrete: index [...] int; delta_discrete: index [..., 3] int."""
        if self.name == "bicycle_discrete":
            n_k = len(self.curvature_bins)
            a = jnp.asarray(self.accel_bins, jnp.float32)[index // n_k]
            k = jnp.asarray(self.curvature_bins, jnp.float32)[index % n_k]
            return jnp.stack([a, k], axis=-1)
        if self.name == "delta_discrete":
            cols = [jnp.asarray(b, jnp.float32)[index[..., i]]
                    for i, b in enumerate((self.dx_bins, self.dy_bins, self.dyaw_bins))]
            return jnp.stack(cols, axis=-1)
        raise ValueError(f"{self.name}: not a discrete space")

    def to_index(self, action):
        """Dynamics action [..., action_dim] -> the nearest bin (per dimension)."""
        if self.name == "bicycle_discrete":
            ia = _nearest(action[..., 0], self.accel_bins)
            ik = _nearest(action[..., 1], self.curvature_bins)
            return ia * len(self.curvature_bins) + ik
        if self.name == "delta_discrete":
            return jnp.stack([_nearest(action[..., i], b)
                              for i, b in enumerate((self.dx_bins, self.dy_bins, self.dyaw_bins))], axis=-1)
        raise ValueError(f"{self.name}: not a discrete space")

    def clip(self, action):
        """A continuous action clipped to the space's bounds."""
        return jnp.clip(action, -self.bound, self.bound)


def make_space(name: str, dyn_params=None, bins=None) -> ActionSpace:
    """ActionSpace from params: sim.dynamics (bicycle bounds) and baselines.bins."""
    if name.startswith("bicycle"):
        d = dyn_params
        dynamics = BicycleModel() if d is None else BicycleModel(dt=d.dt, max_accel=d.max_accel,
                                                                max_steering=d.max_steering)
    else:
        dynamics = DeltaLocal() if dyn_params is None else DeltaLocal(dt=dyn_params.dt)
    kw = {}
    if bins is not None:
        kw = dict(accel_bins=tuple(bins.accel), curvature_bins=tuple(bins.curvature), dx_bins=tuple(bins.dx),
                  dy_bins=tuple(bins.dy), dyaw_bins=tuple(bins.dyaw))
    return ActionSpace(name, dynamics, **kw)
