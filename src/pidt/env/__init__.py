"""A vectorised reinforcement-learning environment over pidt.sim (docs/baselines.md).

`DrivingEnv` resets and steps a batch of scenarios in one jit-compiled call:
the SDC is driven by the agent's action through a dynamics model, the other
objects replay their log or follow IDM, the reward is the paper's per-step
reward (pidt.rewards) and the observation is the DT's (pidt.obs).
`pidt.env.spaces` holds the action spaces, discrete bins included.
"""

from pidt.env.core import DrivingEnv, EnvState, StepInfo, make_env  # noqa: F401
from pidt.env.spaces import ActionSpace, make_space  # noqa: F401
