import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbvd_jax.core.networks import (
    MIXERS,
    AgentRNN,
    QMixer,
    VDNMixer,
    agent_inputs,
    make_mixer,
    unroll_agent,
    unroll_agent_hoisted,
    unroll_agent_pair,
)

N, A, OBS, H, S = 3, 4, 5, 8, 6
D = OBS + A + N


def _agent(key=0):
    module = AgentRNN(num_actions=A, hidden_dim=H)
    params = jax.jit(module.init)(jax.random.key(key), jnp.zeros((N, H)), jnp.zeros((N, D)))
    return module, params


def test_qmix_monotonic_in_agent_qs():
    mixer = QMixer(embed_dim=8, hypernet_dim=16)

    @jax.jit
    @jax.vmap
    def min_grad(key):
        # Fresh random params and 64 random (qs, state) points per key.
        k_init, k_q, k_s = jax.random.split(key, 3)
        params = mixer.init(k_init, jnp.zeros(N), jnp.zeros(S))
        qs = 10.0 * jax.random.normal(k_q, (64, N))
        state = 3.0 * jax.random.normal(k_s, (64, S))
        grads = jax.vmap(jax.grad(mixer.apply, argnums=1), in_axes=(None, 0, 0))(params, qs, state)
        return jnp.min(grads)

    assert bool(jnp.all(min_grad(jax.random.split(jax.random.key(0), 50)) >= 0.0))


def test_qmix_leading_dims():
    mixer = QMixer()
    params = jax.jit(mixer.init)(jax.random.key(0), jnp.zeros(N), jnp.zeros(S))
    qs = jax.random.normal(jax.random.key(1), (4, 2, N))
    state = jax.random.normal(jax.random.key(2), (4, 2, S))
    apply = jax.jit(mixer.apply)
    out = apply(params, qs, state)
    assert out.shape == (4, 2)
    np.testing.assert_allclose(out[3, 1], apply(params, qs[3, 1], state[3, 1]), rtol=1e-5)


def test_qmix_pytorch_init_bounds_every_parameter_by_its_fan_in():
    """Kernels and biases uniform in +-1/sqrt(fan_in), as PyTorch's nn.Linear."""
    n, S_ = 6, 17
    params = QMixer(param_init="pytorch").init(jax.random.key(0), jnp.zeros(n), jnp.zeros(S_))
    fan_in = {"hyper_w1_1": 64, "hyper_w2_1": 64, "hyper_b2_1": 32}  # the rest read the state
    for name, layer in params["params"].items():
        bound = 1.0 / np.sqrt(fan_in.get(name, S_))
        for leaf in ("kernel", "bias"):
            x = np.asarray(layer[leaf])
            assert np.abs(x).max() <= bound, (name, leaf)
            if x.size >= 32:  # a uniform's spread, not a constant
                assert 0.4 * bound < x.std() < 0.75 * bound, (name, leaf)
    flax = QMixer(param_init="flax").init(jax.random.key(0), jnp.zeros(n), jnp.zeros(S_))
    assert all(not np.asarray(layer["bias"]).any() for layer in flax["params"].values())
    with pytest.raises(ValueError, match="pytorch, flax"):
        QMixer(param_init="torch").init(jax.random.key(0), jnp.zeros(n), jnp.zeros(S_))


def test_qmix_initial_gain_is_smaller_under_the_pytorch_init():
    """The mean of sum_a dQ_tot/dQ_a at init: 5.8 (pytorch) against 38.6 (flax) for 6
    agents and 17 state features (QMixer's docstring); the test bounds the ratio."""
    n, S_ = 6, 17
    qs = jax.random.normal(jax.random.key(1), (512, n))
    states = jax.random.normal(jax.random.key(2), (512, S_))

    def gain(param_init):
        mixer = QMixer(param_init=param_init)
        params = mixer.init(jax.random.key(3), qs[0], states[0])
        grads = jax.vmap(jax.grad(mixer.apply, argnums=1), in_axes=(None, 0, 0))(params, qs, states)
        return float(grads.sum(-1).mean())

    pytorch, flax = gain("pytorch"), gain("flax")
    assert 2.0 < pytorch < 12.0
    assert flax > 4.0 * pytorch


def test_vdn_is_sum():
    qs = jnp.array([[1.0, 2.0, -4.0], [0.5, 0.5, 0.0]])
    mixer = make_mixer("vdn")
    assert isinstance(mixer, VDNMixer)
    params = mixer.init(jax.random.key(0), qs, jnp.zeros((2, S)))
    np.testing.assert_allclose(mixer.apply(params, qs, jnp.zeros((2, S))), [-1.0, 1.0])


def test_make_mixer_registry():
    assert set(MIXERS) == {"vdn", "qmix"}
    assert make_mixer("qmix", embed_dim=16).embed_dim == 16
    with pytest.raises(ValueError, match="qmix"):
        make_mixer("qtran")


def test_agent_inputs_layout():
    obs = jnp.arange(2 * N * OBS, dtype=jnp.float32).reshape(2, N, OBS)
    last = jnp.array([[-1, -1, -1], [0, 3, 2]])
    x = agent_inputs(obs, last, A)
    assert x.shape == (2, N, D)
    np.testing.assert_array_equal(x[..., :OBS], obs)
    np.testing.assert_array_equal(x[0, :, OBS : OBS + A], 0.0)  # "no last action"
    np.testing.assert_array_equal(x[1, :, OBS : OBS + A], np.eye(A)[[0, 3, 2]])
    np.testing.assert_array_equal(x[0, :, OBS + A :], np.eye(N))
    np.testing.assert_array_equal(x[1, :, OBS + A :], np.eye(N))


def test_q_values_matches_call_head():
    module, params = _agent()
    h = jax.random.normal(jax.random.key(1), (2, N, H))
    x = jax.random.normal(jax.random.key(2), (2, N, D))
    h_new, q = jax.jit(module.apply)(params, h, x)
    assert h_new.shape == (2, N, H) and q.shape == (2, N, A)
    q_head = jax.jit(functools.partial(module.apply, method=AgentRNN.q_values))
    np.testing.assert_allclose(q_head(params, h_new), q)


def test_init_keys_give_different_params():
    _, p0 = _agent(0)
    _, p1 = _agent(1)
    diffs = jax.tree.map(lambda a, b: bool(jnp.any(a != b)), p0, p1)
    # Biases start at zero in both; every kernel must differ.
    kernels = [d for path, d in jax.tree_util.tree_leaves_with_path(diffs) if "kernel" in str(path)]
    assert kernels and all(kernels)


def _unroll_inputs(T=6, B=2):
    inputs = jax.random.normal(jax.random.key(3), (T, B, N, D))
    h0 = jax.random.normal(jax.random.key(4), (B, N, H)) * 0.5
    return inputs, h0


@pytest.mark.parametrize("unroll", [1, 4])  # 4 does not divide T = 6: a remainder trip
def test_unroll_matches_python_loop(unroll):
    module, params = _agent()
    inputs, h0 = _unroll_inputs()
    resets = jnp.zeros(inputs.shape[:2], bool).at[2, 1].set(True)
    run = jax.jit(unroll_agent, static_argnums=(0, 5))
    hs, qs = run(module, params, inputs, resets, h0, unroll)
    step = jax.jit(module.apply)
    h = h0
    for t in range(inputs.shape[0]):
        h = jnp.where(resets[t][:, None, None], 0.0, h)
        h, q = step(params, h, inputs[t])
        np.testing.assert_allclose(hs[t], h, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(qs[t], q, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("unroll, remat", [(1, False), (4, True)])
def test_hoisted_unroll_is_the_cells_step_by_step(unroll, remat):
    """Outside the scan only what does not depend on the hidden state: every hidden
    state and Q of both parameter sets is the module's own step's."""
    module, params = _agent()
    _, target = _agent(key=7)
    inputs, h0 = _unroll_inputs()
    run = jax.jit(unroll_agent_hoisted, static_argnums=(3, 4))
    hs, qs, ths, tqs = run(params, inputs, h0, unroll, remat, target)
    step = jax.jit(module.apply)
    h, th = h0, h0
    for t in range(inputs.shape[0]):
        h, q = step(params, h, inputs[t])
        th, tq = step(target, th, inputs[t])
        for got, want in ((hs[t], h), (qs[t], q), (ths[t], th), (tqs[t], tq)):
            np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    alone = run(params, inputs, h0, unroll, remat, None)
    assert len(alone) == 2
    np.testing.assert_allclose(alone[1], qs, rtol=1e-6, atol=1e-7)
    assert not np.allclose(tqs, qs, atol=1e-3)  # the two sets really differ


@pytest.mark.parametrize("remat", [False, True])
def test_hoisted_unroll_has_the_cells_gradient(remat):
    module, params = _agent()
    _, target = _agent(key=7)
    inputs, h0 = _unroll_inputs()
    w = jax.random.normal(jax.random.key(9), (A,))

    def loss(unroll_fn, p):
        hs, qs, _, tqs = unroll_fn(p)
        # The target half under stop_gradient, as the learner has it.
        return jnp.sum(jnp.tanh(qs) @ w) + jnp.sum(hs**2) + jnp.sum(qs * tqs)

    tg = jax.lax.stop_gradient(target)
    cell = jax.grad(lambda p: loss(lambda p: unroll_agent_pair(module, p, tg, inputs, h0), p))
    hoisted = jax.grad(
        lambda p: loss(lambda p: unroll_agent_hoisted(p, inputs, h0, 1, remat, tg), p)
    )
    want, got = jax.jit(cell)(params), jax.jit(hoisted)(params)
    for (path, a), b in zip(
        jax.tree_util.tree_leaves_with_path(want), jax.tree.leaves(got), strict=True
    ):
        assert float(jnp.abs(a).max()) > 0, path
        np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-5, err_msg=str(path))


def test_unroll_reset_equals_fresh_start():
    module, params = _agent()
    inputs, h0 = _unroll_inputs()
    t_reset = 3
    resets = jnp.zeros(inputs.shape[:2], bool).at[t_reset, 0].set(True)
    hs, qs = unroll_agent(module, params, inputs, resets, h0)
    fresh_resets = jnp.zeros_like(resets[t_reset:])
    hs_f, qs_f = unroll_agent(module, params, inputs[t_reset:], fresh_resets, jnp.zeros_like(h0))
    np.testing.assert_allclose(hs[t_reset:, 0], hs_f[:, 0], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(qs[t_reset:, 0], qs_f[:, 0], rtol=1e-5, atol=1e-6)
    # The episode without a reset carries its history, so it must differ from a fresh start.
    assert not np.allclose(qs[t_reset:, 1], qs_f[:, 1], atol=1e-4)
