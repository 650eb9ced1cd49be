"""Learned policies as hashable actor builders for the simulator.

`DTPolicy(...)(params)` is a pidt.sim Actor driving the SDC with the network
whose parameters are `params` (an nnx pure dict), observing through pidt.obs
and conditioning on the return-to-go (pidt.policy).  The builder is a frozen
dataclass, so jit caches (expert.expert_episodes, evaluate.evaluate_batch)
compile once per network architecture, with the weights as arguments.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from flax import nnx

from pidt import obs as O
from pidt import rewards as R
from pidt.models.quant import check_precision
from pidt.obs_types import ObsConfig
from pidt.policy import pack_policy, policy_actor
from pidt.sim.dynamics import BicycleModel


@dataclass(frozen=True)
class DTPolicy:
    graphdef: Any
    obs_cfg: ObsConfig
    num_candidates: int
    reward_cfg: Any  # pidt.config.Reward
    target_return: float
    refine: bool = True
    dynamics: BicycleModel = BicycleModel()

    def __call__(self, params):
        """params: the nnx pure dict, or (pure dict, per-layer weights) from a packed dt_policy."""
        variables, layers = params if isinstance(params, tuple) else (params, None)
        net = nnx.merge(self.graphdef, variables)
        return policy_actor(
            net,
            observe=lambda s, ctx: O.observe(s, ctx, self.obs_cfg),
            reward_fn=lambda s: R.state_reward(s, self.reward_cfg),
            target_return=self.target_return,
            prepare=lambda s: O.prepare(s, self.obs_cfg, self.num_candidates),
            refine=self.refine,
            dynamics=self.dynamics,
            layers=layers,
            discount=self.reward_cfg.discount,  # the return-to-go update inverts the relabeling
        )


EXPERT_MANIFEST = Path("data/expert/manifest.json")


def resolve_target_return(value, manifest: Path = EXPERT_MANIFEST) -> float:
    """A return-to-go target: a number as given, or "expert" = the mean
    initial return g_0 of the noise-free expert episodes (the rollout
    stage's manifest): what the expert itself earns, rather than the 80 of a
    perfect episode that few scenarios allow."""
    if value != "expert":
        return float(value)
    try:
        m = json.loads(Path(manifest).read_text())
    except (OSError, ValueError) as exc:
        raise FileNotFoundError(f"target return 'expert' needs the expert episodes' manifest: {exc}") from None
    g0 = np.asarray(m["return_to_go_0"]["per_episode"], np.float64)
    clean = np.asarray(m.get("noise_copy", [0] * len(g0))) == 0
    return float(g0[clean].mean())


def dt_policy(net, params, target_return: float | str | None = None,
              precision: str = "float32") -> tuple[DTPolicy, Any]:
    """(builder, weights) for a PolicyNet under the run's params.

    target_return: a number or "expert" (resolve_target_return); default
    params.policy.target_return.  precision bfloat16 / int8: the weights are
    the packed ones the deployed controller runs (`pidt.policy.pack_policy`)."""
    layers = None
    if check_precision(precision) != "float32":
        net, layers = pack_policy(net, precision)
    graphdef, variables = nnx.split(net)
    d = params.sim.dynamics
    builder = DTPolicy(
        graphdef=graphdef, obs_cfg=O.obs_config(params.obs), num_candidates=params.obs.roadgraph_candidates,
        reward_cfg=params.reward,
        target_return=resolve_target_return(params.policy.target_return if target_return is None
                                            else target_return),
        refine=params.policy.refine,
        dynamics=BicycleModel(dt=d.dt, max_accel=d.max_accel, max_steering=d.max_steering),
    )
    weights = nnx.to_pure_dict(variables)
    return builder, weights if layers is None else (weights, layers)
