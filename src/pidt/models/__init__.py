"""Networks: scene encoder, Decision Transformer, port-Hamiltonian refinement."""

from pidt.models.build import PolicyNet, build_model, obs_config_from_params, parameter_counts
from pidt.models.dt import DecisionTransformer, DTConfig, KVCache, config_from_params, preset
from pidt.models.encoder import SceneEncoder
from pidt.models.phnn import PHNN, PhnnConfig, phnn_loss

__all__ = ["PolicyNet", "build_model", "obs_config_from_params", "parameter_counts",
           "DecisionTransformer", "DTConfig", "KVCache", "config_from_params", "preset",
           "SceneEncoder", "PHNN", "PhnnConfig", "phnn_loss"]
