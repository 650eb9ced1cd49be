"""The baseline rows of the paper's Tables II and III, as this pipeline trains them.

Each row names its family (the algorithm), action space, the agents it
trains against, the output kind its network's head has
(pidt.baselines.policy) and the paper row it stands for (its numbers: pidt.report).  LatentDriver
has the paper's numbers only (pidt.report.PAPER_ONLY): there is no public
method to re-run.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Row:
    name: str  # baselines.rows entry; models/baselines/<name>/seed-N
    family: str  # bc | dqn | dqfd | ppo | sac
    space: str  # pidt.env.spaces name
    others: str | None  # agents it trains against (None: supervised on expert data)
    kind: str  # pidt.baselines.policy output kind
    label: str  # the report's row label
    paper: str  # key into pidt.report's PAPER_TABLE2 / PAPER_TABLE3

    @property
    def rl(self) -> bool:
        return self.family in ("dqn", "dqfd", "ppo", "sac")


ROWS = {r.name: r for r in (
    Row("wayformer", "bc", "delta", None, "waypoints", "Wayformer-style (Delta)", "Wayformer"),
    Row("bc_delta", "bc", "delta", None, "delta", "BC (Delta)", "BC (Delta)"),
    Row("bc_delta_discrete", "bc", "delta_discrete", None, "delta_discrete", "BC (Delta, discrete)",
        "BC (Delta, discrete)"),
    Row("dqn_idm", "dqn", "bicycle_discrete", "idm", "q", "DQN (bicycle discrete, trained vs IDM)", "DQN (IDM)"),
    Row("dqn_playback", "dqn", "bicycle_discrete", "playback", "q", "DQN (bicycle discrete, trained vs playback)",
        "DQN (playback)"),
    Row("ppo", "ppo", "bicycle", "playback", "gaussian", "PPO (EasyChauffeur-style, bicycle)", "PPO"),
    Row("dqfd", "dqfd", "bicycle_discrete", "playback", "q", "DQfD (bicycle discrete)", "DQfD"),
    Row("sac", "sac", "bicycle", "playback", "gaussian", "SAC (bicycle)", "SAC"),
    Row("bc_sac", "sac", "bicycle", "playback", "gaussian", "BC-SAC (bicycle)", "BC-SAC"),
)}

# Reference policies scored beside the rows: the uniform-random policy of
# each RL action space (every RL row must beat it on failure).
RANDOM_REFERENCES = {"random_bicycle_discrete": ("bicycle_discrete", "Uniform random (bicycle discrete)"),
                     "random_bicycle": ("bicycle", "Uniform random (bicycle)")}

def selected(params) -> list[Row]:
    return [ROWS[name] for name in params.baselines.rows]
