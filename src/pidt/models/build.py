"""The trained network: the Decision Transformer plus the optional PHNN."""

from __future__ import annotations

from flax import nnx

from pidt.models.dt import DecisionTransformer, DTConfig, config_from_params, count_params
from pidt.models.phnn import PHNN, PhnnConfig, phnn_config_from_params
from pidt.obs_types import ObsConfig


class PolicyNet(nnx.Module):
    def __init__(self, dt_cfg: DTConfig, phnn_cfg: PhnnConfig | None = None,
                 obs_cfg: ObsConfig = ObsConfig(), *, rngs: nnx.Rngs):
        self.dt = DecisionTransformer(dt_cfg, obs_cfg, rngs=rngs)
        self.phnn = PHNN(phnn_cfg, rngs=rngs) if phnn_cfg is not None else None


def obs_config_from_params(obs) -> ObsConfig:
    """ObsConfig from the `obs` section of params.yaml (lights: the interface default)."""
    from pidt.obs import obs_config

    return obs_config(obs)


def build_model(params, seed: int | None = None, obs_cfg: ObsConfig | None = None) -> PolicyNet:
    """PolicyNet from a whole `pidt.config.Params` (model, sim.dynamics, obs, seed)."""
    dt_cfg = config_from_params(params.model, params.sim.dynamics)
    phnn_cfg = phnn_config_from_params(params.model.phnn) if params.model.phnn.enabled else None
    obs_cfg = obs_config_from_params(params.obs) if obs_cfg is None else obs_cfg
    return PolicyNet(dt_cfg, phnn_cfg, obs_cfg, rngs=nnx.Rngs(params.seed if seed is None else seed))


def parameter_counts(net: PolicyNet) -> dict[str, int]:
    dt = net.dt
    counts = {
        "encoder": count_params(dt.encoder),
        "blocks": count_params(dt.blocks),
        "dt_total": count_params(dt),
        "phnn": count_params(net.phnn) if net.phnn is not None else 0,
    }
    counts["embeddings_and_head"] = counts["dt_total"] - counts["encoder"] - counts["blocks"]
    counts["total"] = counts["dt_total"] + counts["phnn"]
    return counts
