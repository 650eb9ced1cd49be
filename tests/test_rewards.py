import jax.numpy as jnp
import numpy as np

from pidt import rewards
from pidt.config import Reward
from pidt.sim.metrics import MetricResult


def test_reward_terms():
    m = lambda v, ok=(True,): MetricResult(jnp.asarray(v, jnp.float32), jnp.asarray(ok))
    cases = [  # log divergence, offroad, overlap, log valid -> reward
        (0.1, 0, 0, True, 1.0), (0.25, 0, 0, True, 0.0), (0.1, 1, 0, True, -1.0),
        (0.1, 0, 1, True, -9.0), (0.5, 1, 1, True, -12.0), (0.1, 0, 0, False, 0.0),
    ]
    for div, off, ovl, ok, want in cases:
        got = rewards.reward_from_metrics({"log_divergence": m([div], [ok]), "offroad": m([off]),
                                           "overlap": m([ovl])}, Reward(), 0)
        assert float(got) == want, (div, off, ovl, ok)


def test_returns_to_go_is_sum_of_later_rewards():
    r = jnp.array([[1.0, 0.0, -2.0, 1.0, -10.0]])
    np.testing.assert_allclose(rewards.returns_to_go(r), [[-10.0, -11.0, -11.0, -9.0, -10.0]])
    g = rewards.returns_to_go(r, discount=0.5)
    np.testing.assert_allclose(g[0, -2], 1.0 + 0.5 * -10.0)
    masked = rewards.returns_to_go(r, jnp.array([[True, True, True, False, False]]))
    np.testing.assert_allclose(masked, [[-1.0, -2.0, -2.0, 0.0, 0.0]])
