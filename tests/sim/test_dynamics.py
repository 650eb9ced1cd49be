import jax.numpy as jnp
import numpy as np

from pidt.sim.dynamics import BicycleModel, DeltaGlobal, DeltaLocal, Kinematics


def _state(x, y, yaw, speed, valid=True):
    yaw = jnp.asarray(yaw, jnp.float32)
    speed = jnp.asarray(speed, jnp.float32)
    return Kinematics(jnp.asarray(x, jnp.float32), jnp.asarray(y, jnp.float32), yaw,
                      speed * jnp.cos(yaw), speed * jnp.sin(yaw),
                      jnp.broadcast_to(jnp.asarray(valid), yaw.shape))


def test_bicycle_inverse_recovers_forward_action():
    model = BicycleModel()
    now = _state([0.0, 5.0, -3.0], [0.0, 1.0, 2.0], [0.1, -2.0, 3.0], [8.0, 3.0, 12.0])
    action = jnp.array([[1.5, 0.05], [-3.0, -0.2], [0.5, 0.01]])
    nxt = model.forward(now, action, jnp.ones(3, bool))
    recovered, valid = model.inverse(now, nxt)
    assert valid.all()
    np.testing.assert_allclose(recovered, action, atol=2e-3)


def test_bicycle_forward_clips_and_follows_formula():
    model = BicycleModel()
    now = _state([0.0], [0.0], [0.0], [10.0])
    nxt = model.forward(now, jnp.array([[100.0, 0.0]]), jnp.ones(1, bool))
    # a clipped to 6: x' = x + v dt + a dt^2 / 2, v' = v + a dt
    np.testing.assert_allclose(nxt.x, [10.0 * 0.1 + 0.5 * 6.0 * 0.01], rtol=1e-6)
    np.testing.assert_allclose(nxt.speed, [10.6], rtol=1e-6)


def test_bicycle_inverse_slow_objects_have_no_curvature():
    model = BicycleModel()
    now = _state([0.0], [0.0], [0.0], [0.5])
    nxt = _state([0.05], [0.01], [0.3], [0.55])
    action, valid = model.inverse_raw(now, nxt)
    assert action[0, 1] == 0.0 and valid[0]


def test_bicycle_inverse_invalid_gives_zero():
    model = BicycleModel()
    now = _state([0.0], [0.0], [0.0], [5.0], valid=False)
    nxt = _state([0.5], [0.0], [0.0], [6.0])
    action, valid = model.inverse(now, nxt)
    assert not valid[0] and np.all(np.asarray(action) == 0)


def test_delta_models_round_trip():
    now = _state([1.0, -2.0], [0.5, 3.0], [0.3, -1.0], [4.0, 7.0])
    nxt = _state([1.3, -1.5], [0.9, 2.2], [0.35, -0.9], [4.5, 6.0])
    for model in (DeltaGlobal(), DeltaLocal()):
        action, valid = model.inverse(now, nxt)
        out = model.forward(now, action, valid)
        np.testing.assert_allclose(out.x, nxt.x, atol=1e-5)
        np.testing.assert_allclose(out.y, nxt.y, atol=1e-5)
        np.testing.assert_allclose(out.yaw, nxt.yaw, atol=1e-5)
