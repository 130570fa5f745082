"""Shapes, rollout semantics, stop-gradients and RS/LS inputs of the MBVD imagination module."""

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbvd_jax.core.imagination import WorldModel, future_window
from mbvd_jax.core.imagination import imagine as imagine_eager
from mbvd_jax.core.model_terms import RolloutSpec, WorldModelInputs, world_model_forward

N, A, H, ZA, S, M = 3, 5, 16, 4, 7, 32  # agents, actions, hidden, latent per agent, state, width
Z = N * ZA
T, B = 6, 2
# Test data come from NumPy: jitting jax.random (threefry) costs seconds of CPU compile each time.
RNG = np.random.default_rng(0)


def rand(*shape, rng=RNG, scale=1.0):
    return jnp.asarray(scale * rng.standard_normal(shape), jnp.float32)


def random_params(tree, seed=0):
    """Random values in the shapes of an ``init`` tree: kernels ~ N(0, 1/fan_in), biases ~ 0.1 N."""
    rng = np.random.default_rng(seed)
    fill = lambda x: rand(*x.shape, rng=rng, scale=x.shape[-2] ** -0.5 if x.ndim >= 2 else 0.1)
    return jax.tree.map(fill, tree)


Q_HEAD = nn.Dense(A)
Q_PARAMS = random_params(jax.eval_shape(Q_HEAD.init, jax.random.key(0), jnp.zeros((N, H))), 9)


def q_fn(h, q_params=Q_PARAMS):
    return Q_HEAD.apply(q_params, h)


@functools.cache
def make_wm(**kw):
    """A ``WorldModel`` and parameters with the exact tree its ``init`` builds."""
    wm = WorldModel(N, A, H, ZA, S, mlp_dim=M, **kw)
    return wm, random_params(jax.eval_shape(wm.init, jax.random.key(0), jnp.zeros((N, H))))


@functools.cache
def _batch():
    rng = np.random.default_rng(1)
    avail = rng.uniform(size=(T + 1, B, N, A)) > 0.3
    avail[..., 0] = True  # at least one available action per agent
    return dict(
        h_post=jnp.tanh(rand(T + 1, B, N, H, rng=rng)),
        h_online=jnp.tanh(rand(T + 1, B, N, H, rng=rng)),
        actions=jnp.asarray(rng.integers(0, A, (T, B, N)), jnp.int32),
        avail=jnp.asarray(avail),
        states=rand(T + 1, B, S, rng=rng),
        # Episode 0 fills all T+1 steps, episode 1 only the first 4.
        valid=jnp.asarray(np.arange(T + 1)[:, None] < np.array([T + 1, 4])),
        key=jax.random.key(7),
    )


def make_batch():
    return dict(_batch())


def call_forward(wm, params, batch, spec, **kw):
    """world_model_forward of a test batch: a dict of the inputs and the key."""
    inputs = WorldModelInputs(**{k: v for k, v in batch.items() if k != "key"})
    return world_model_forward(wm, params, q_fn, inputs, batch["key"], spec, **kw)


@functools.partial(jax.jit, static_argnums=(0, 3))
def _forward(wm, params, batch, spec):
    return call_forward(wm, params, batch, spec)


def forward(
    wm,
    params,
    batch,
    mode="imagine",
    horizon=3,
    action_loss="ce",
    prior_input="sample",
    td_through_prior=True,
    td_through_encoder=True,
):
    # The spec is the static argument: equal options give one compiled forward.
    spec = RolloutSpec(
        mode, horizon, action_loss, prior_input, td_through_prior, td_through_encoder
    )
    return _forward(wm, params, batch, spec)


imagine = jax.jit(imagine_eager, static_argnums=(1, 2, 6))


def count(tree):
    return sum(x.size for x in jax.tree.leaves(tree))


def grad_norms(grads):
    """Squared gradient norm per layer, keyed by its path without the leaf name ("encoder/mean")."""
    out = {}
    for path, g in jax.tree_util.tree_flatten_with_path(grads["params"])[0]:
        name = "/".join(p.key for p in path[:-1])
        out[name] = out.get(name, 0.0) + float(jnp.sum(jnp.square(g)))
    return out


def group_norm(norms, prefix):
    return sum(v for name, v in norms.items() if name.startswith(prefix))


def test_method_shapes():
    wm, p = make_wm(use_fa_head=True)
    f32 = lambda *shape: jax.ShapeDtypeStruct(shape, jnp.float32)
    shape = lambda method, *args: jax.eval_shape(
        functools.partial(wm.apply, method=method), p, *args
    )
    mean, logvar = shape(WorldModel.encode, f32(T + 1, B, N, H))
    assert mean.shape == logvar.shape == (T + 1, B, N, ZA)
    assert shape(WorldModel.decode, f32(T + 1, B, N, ZA)).shape == (T + 1, B, N, H)
    pm, pl = shape(WorldModel.prior, f32(B, Z), f32(B, N, A))
    assert pm.shape == pl.shape == (B, Z)
    rec, logits = shape(WorldModel.prior_decode, f32(B, Z))
    assert rec.shape == (B, Z) and logits.shape == (B, N, A)
    assert shape(WorldModel.fa_logits, f32(B, N, ZA)).shape == (B, N, A)
    assert shape(WorldModel.aggregate, f32(4, B, Z)).shape == (B, S)

    # tanh output reaches the negative half of a GRU state.
    lat = 3.0 * rand(B, N, ZA)
    h_hat = jax.jit(functools.partial(wm.apply, method=WorldModel.decode))(p, lat)
    assert jnp.all(jnp.abs(h_hat) <= 1.0) and jnp.any(h_hat < 0)
    # Distinct action decoder per agent: same input, different logits.
    _, logits = jax.jit(functools.partial(wm.apply, method=WorldModel.prior_decode))(
        p, jnp.ones((B, Z))
    )
    assert not jnp.allclose(logits[:, 0], logits[:, 1])
    assert p["params"]["prior_decoder"]["action_decoders"]["hidden"]["kernel"].shape == (N, Z, M)
    # One action embedding shared by the agents; their codes sit side by side in the trunk.
    prior = p["params"]["prior_net"]
    assert prior["action_embed"]["kernel"].shape == (A, 4)
    assert prior["trunk"]["hidden"]["kernel"].shape == (M + 4 * N, M)


def test_parameter_count_independent_of_horizon():
    wm, p = make_wm()
    batch = make_batch()
    s1, _, m1 = forward(wm, p, batch, horizon=1)
    s5, _, m5 = forward(wm, p, batch, horizon=5)
    assert s1.shape == s5.shape == (T + 1, B, S)
    assert "imagine_err_5" in m5 and "imagine_err_2" not in m1
    # Same parameters, other rollout: the aggregated state reads k + 1 latents.
    assert not jnp.allclose(s1, s5)
    # The aggregator holds one GRU cell: 3 input kernels [Z, S], 3 recurrent [S, S], 4 biases.
    assert count(p["params"]["aggregator"]) == 3 * Z * S + 3 * S * S + 4 * S
    _wm_rs, p_rs = make_wm(aggregate_states=True)
    assert count(p_rs["params"]["aggregator"]) == 3 * S * S + 3 * S * S + 4 * S
    assert count(p) - count(p["params"]["aggregator"]) == count(p_rs) - count(
        p_rs["params"]["aggregator"]
    )


def test_aggregate_reads_furthest_latent_first():
    wm, p = make_wm()
    seq = rand(4, B, Z)
    cell = nn.GRUCell(features=S)
    carry = jnp.zeros((B, S))
    for x in seq[::-1]:  # seq[k] first, seq[0] = s_hat_t last
        carry, _ = cell.apply({"params": p["params"]["aggregator"]}, carry, x)
    got = wm.apply(p, seq, method=WorldModel.aggregate)
    np.testing.assert_allclose(got, carry, rtol=1e-5, atol=1e-6)
    assert not jnp.allclose(got, wm.apply(p, seq[::-1], method=WorldModel.aggregate))


@functools.partial(jax.jit, static_argnames=("wm", "k"))
def imagine_reference(wm, p, latent0, h0, avail, k):
    """Python-loop rollout of the spec, one step at a time."""
    latents, latent, h = [latent0], latent0, h0
    for i in range(k):
        mask = avail
        if wm.use_fa_head and i > 0:
            mask = wm.apply(p, latent.reshape(B, N, ZA), method=WorldModel.fa_mask)
        u = jnp.argmax(jnp.where(mask, q_fn(h), -jnp.inf), -1)
        latent, _ = wm.apply(p, latent, jax.nn.one_hot(u, A), method=WorldModel.prior)
        h = wm.apply(p, latent.reshape(B, N, ZA), method=WorldModel.decode)
        latents.append(latent)
    return jnp.stack(latents)


@pytest.mark.parametrize("use_fa_head", [False, True])
def test_imagine_matches_python_reference(use_fa_head):
    wm, p = make_wm(use_fa_head=use_fa_head)
    batch = make_batch()
    latent0 = rand(B, Z)
    h0, avail = batch["h_online"][0], batch["avail"][0]
    got = imagine(p, wm, q_fn, latent0, h0, avail, 3)
    assert got.shape == (4, B, Z)
    np.testing.assert_allclose(got[0], latent0)
    want = imagine_reference(wm, p, latent0, h0, avail, 3)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    # Q values of step 0 handed in by the caller give the same rollout.
    given = imagine(p, wm, q_fn, latent0, h0, avail, 3, q_fn(h0))
    np.testing.assert_allclose(given, got, rtol=1e-6)
    # The mask matters: forbidding the greedy first action changes the rollout.
    greedy = jax.nn.one_hot(jnp.argmax(q_fn(h0), -1), A, dtype=bool)
    other = imagine(p, wm, q_fn, latent0, h0, ~greedy, 3)
    assert not jnp.allclose(other[1], got[1])
    np.testing.assert_allclose(other, imagine_reference(wm, p, latent0, h0, ~greedy, 3), atol=1e-6)


def test_imagine_gives_no_gradient_to_action_selection():
    wm, p = make_wm(use_fa_head=True)
    batch = make_batch()
    latent0 = rand(B, Z)
    h0, avail = batch["h_online"][0], batch["avail"][0]

    def rollout_sum(q_params, latent0):
        q = lambda h: q_fn(h, q_params)
        return jnp.sum(imagine_eager(p, wm, q, latent0, h0, avail, 3) ** 2)

    g_q, g_lat = jax.jit(jax.grad(rollout_sum, argnums=(0, 1)))(Q_PARAMS, latent0)
    assert all(jnp.all(g == 0.0) for g in jax.tree.leaves(g_q))
    assert jnp.any(g_lat != 0.0)


def test_future_window_hand_built():
    # x[t, b] = 10 t + b, T + 1 = 4 steps; episode 1 is filled for t < 2 only.
    x = (10.0 * jnp.arange(4)[:, None] + jnp.arange(2)[None, :])[..., None]
    valid = jnp.array([[1, 1], [1, 1], [1, 0], [1, 0]], bool)
    got = future_window(x, 2, valid)[..., 0]  # [k+1, T+1, B]
    want = np.array(
        [
            [[0, 1], [10, 11], [20, 0], [30, 0]],  # i = 0: the step itself
            [[10, 11], [20, 0], [30, 0], [0, 0]],  # i = 1
            [[20, 0], [30, 0], [0, 0], [0, 0]],  # i = 2
        ],
        np.float32,
    )
    np.testing.assert_array_equal(got, want)
    assert future_window(x, 2).shape == (3, 4, 2, 1)
    np.testing.assert_array_equal(future_window(x, 2)[2, 1, :, 0], [30, 31])


def td_like(wm, batch, mode, horizon=3, **opts):
    """Stand-in for the TD loss: a fixed nonlinear function of the mixer state concat(s, s_roll)."""
    w = rand(2 * S)

    def loss(params):
        s_roll, _, _ = forward(wm, params, batch, mode=mode, horizon=horizon, **opts)
        mixer_state = jnp.concatenate([batch["states"], s_roll], -1)
        return jnp.sum(jnp.tanh(mixer_state @ w))

    return loss


def test_td_gradient_reaches_aggregator_prior_encoder_only():
    wm, p = make_wm(use_fa_head=True)
    norms = grad_norms(jax.jit(jax.grad(td_like(wm, make_batch(), "imagine")))(p))
    assert group_norm(norms, "aggregator") > 0.0
    for group in [
        "encoder/hidden",
        "encoder/mean",
        "prior_net/latent_branch/hidden",
        "prior_net/action_embed",
        "prior_net/trunk/out",
        "prior_net/mean",
    ]:
        assert norms[group] > 0.0, group
    zero = [g for g in norms if g.startswith(("decoder", "prior_decoder", "fa_head"))]
    zero += ["encoder/logvar", "prior_net/logvar"]  # rollouts use means only
    assert len(zero) == 10
    for group in zero:
        assert norms[group] == 0.0, group


def test_td_gradient_skips_the_prior_when_asked():
    wm, p = make_wm()
    loss = td_like(wm, make_batch(), "imagine", td_through_prior=False)
    norms = grad_norms(jax.jit(jax.grad(loss))(p))
    assert group_norm(norms, "aggregator") > 0.0 and norms["encoder/mean"] > 0.0
    assert group_norm(norms, "prior") == 0.0 and group_norm(norms, "decoder") == 0.0
    # The forward values are those of the default path: only gradients differ.
    for a, b in zip(
        jax.tree.leaves(forward(wm, p, make_batch())),
        jax.tree.leaves(forward(wm, p, make_batch(), td_through_prior=False)),
        strict=True,
    ):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("td_through_prior", [True, False])
def test_td_gradient_skips_the_encoder_when_asked(td_through_prior):
    wm, p = make_wm()
    opts = dict(td_through_prior=td_through_prior, td_through_encoder=False)
    norms = grad_norms(jax.jit(jax.grad(td_like(wm, make_batch(), "imagine", **opts)))(p))
    assert group_norm(norms, "aggregator") > 0.0
    assert group_norm(norms, "encoder") == 0.0 and group_norm(norms, "decoder") == 0.0
    # The prior still learns from the TD loss through the rollout where asked: the
    # rollout's steps after the first are its outputs.
    assert (group_norm(norms, "prior_net") > 0.0) == td_through_prior
    for a, b in zip(
        jax.tree.leaves(forward(wm, p, make_batch())),
        jax.tree.leaves(forward(wm, p, make_batch(), **opts)),
        strict=True,
    ):
        np.testing.assert_array_equal(a, b)


def test_td_gradient_skips_the_encoder_in_the_real_latents_mode():
    wm, p = make_wm()
    loss = td_like(wm, make_batch(), "real_latents", td_through_encoder=False)
    norms = grad_norms(jax.jit(jax.grad(loss))(p))
    assert group_norm(norms, "aggregator") > 0.0
    assert group_norm(norms, "encoder") == 0.0 and group_norm(norms, "prior") == 0.0


@pytest.mark.parametrize("flag", [True, False])
def test_the_config_sets_both_gradient_paths_of_the_rollout(flag):
    from toy_env import CoordinationGame

    from mbvd_jax import config as C
    from mbvd_jax.core.learner import rollout_spec
    from mbvd_jax.core.program import build_learner

    mbvd = {"td_through_encoder": flag, "td_through_prior": not flag}
    cfg = C.from_dict({"algo": "mbvd", "mbvd": mbvd})
    spec = rollout_spec(build_learner(cfg, CoordinationGame(num_actions=4, episode_limit=5)))
    assert spec.td_through_encoder is flag and spec.td_through_prior is (not flag)


def test_td_gradient_in_real_modes():
    batch = make_batch()
    wm, p = make_wm()
    norms = grad_norms(jax.jit(jax.grad(td_like(wm, batch, "real_latents")))(p))
    assert group_norm(norms, "aggregator") > 0 and norms["encoder/mean"] > 0
    assert group_norm(norms, "prior") == 0.0 and group_norm(norms, "decoder") == 0.0
    wm_rs, p_rs = make_wm(aggregate_states=True)
    norms = grad_norms(jax.jit(jax.grad(td_like(wm_rs, batch, "real_states")))(p_rs))
    assert all((v > 0.0) == g.startswith("aggregator") for g, v in norms.items())
    with pytest.raises(ValueError, match="aggregate_states"):
        forward(wm, p, batch, mode="real_states")


def test_reconstruction_targets_are_stop_gradient():
    wm, p = make_wm()
    batch = make_batch()

    rc_prior = jax.jit(jax.grad(lambda params: forward(wm, params, batch)[1]["rc_prior"]))

    # Control: the prior's input (posterior sample at t-1) carries gradient to the encoder.
    assert group_norm(grad_norms(rc_prior(p)), "encoder") > 0.0
    # Cut that path: with a zero input kernel the prior ignores its latent input, so the
    # only remaining path to the encoder would be the target sg(s_hat_{t-1}).
    cut = jax.tree.map(lambda x: x, p)
    kernel = cut["params"]["prior_net"]["latent_branch"]["hidden"]["kernel"]
    cut["params"]["prior_net"]["latent_branch"]["hidden"]["kernel"] = jnp.zeros_like(kernel)
    g = rc_prior(cut)["params"]["encoder"]
    assert all(jnp.all(x == 0.0) for x in jax.tree.leaves(g))

    # Same for L_RC: with a zero encoder input kernel, h_post reaches the loss only as target.
    cut = jax.tree.map(lambda x: x, p)
    cut["params"]["encoder"]["hidden"]["kernel"] = jnp.zeros_like(
        p["params"]["encoder"]["hidden"]["kernel"]
    )
    rc = jax.jit(jax.grad(lambda h, params: forward(wm, params, {**batch, "h_post": h})[1]["rc"]))
    assert jnp.all(rc(batch["h_post"], cut) == 0.0)
    assert jnp.any(rc(batch["h_post"], p) != 0.0)


@pytest.mark.parametrize(("mode", "action_loss"), [("imagine", "ce"), ("real_latents", "mse")])
def test_padding_does_not_leak(mode, action_loss):
    wm, p = make_wm(use_fa_head=True)
    batch = make_batch()
    pad = ~batch["valid"]
    noisy = dict(batch)
    for name in ("h_post", "h_online", "avail", "states"):
        x = batch[name]
        m = pad.reshape(pad.shape + (1,) * (x.ndim - 2))
        noisy[name] = jnp.where(m, jnp.logical_not(x) if x.dtype == bool else x + 3.0, x)
    # actions[t] feeds the prior of t + 1, so padding in actions starts one step earlier.
    noisy["actions"] = jnp.where(pad[1:, :, None], (batch["actions"] + 1) % A, batch["actions"])
    s0, aux0, m0 = forward(wm, p, batch, mode=mode, action_loss=action_loss)
    s1, aux1, m1 = forward(wm, p, noisy, mode=mode, action_loss=action_loss)
    for name in aux0:
        np.testing.assert_allclose(aux0[name], aux1[name], rtol=1e-6, err_msg=name)
    for name in m0:
        np.testing.assert_allclose(m0[name], m1[name], rtol=1e-6, err_msg=name)
    np.testing.assert_allclose(s0[batch["valid"]], s1[batch["valid"]], rtol=1e-6)
    assert all(jnp.isfinite(v) and v > 0 for v in aux0.values())


def test_prior_terms_need_a_previous_filled_step():
    wm, p = make_wm(use_fa_head=True)
    batch = make_batch()
    batch["valid"] = jnp.zeros((T + 1, B), bool).at[0].set(True)  # only t = 0 filled
    _, aux, _ = forward(wm, p, batch)
    assert aux["rc"] > 0 and aux["fa"] > 0
    for name in ("rc_prior", "kl_prior_std", "kl_balance"):
        assert aux[name] == 0.0, name


def test_imagination_error_metric():
    wm, p = make_wm(use_fa_head=True)
    batch = make_batch()
    k = 3
    _, _, metrics = forward(wm, p, batch, horizon=k)
    mean, _ = jax.jit(functools.partial(wm.apply, method=WorldModel.encode))(p, batch["h_post"])
    mean = mean.reshape(T + 1, B, Z)
    rolled = np.asarray(imagine(p, wm, q_fn, mean, batch["h_online"], batch["avail"], k))
    mean, valid = np.asarray(mean), np.asarray(batch["valid"])
    for i in range(1, k + 1):
        errs = [
            np.linalg.norm(rolled[i, t, b] - mean[t + i, b])
            for t in range(T + 1 - i)
            for b in range(B)
            if valid[t, b] and valid[t + i, b]
        ]
        np.testing.assert_allclose(metrics[f"imagine_err_{i}"], np.mean(errs), rtol=1e-5)


def _prior_one_step(wm, p, batch):
    """NumPy-side reference: prior mean of (posterior mean at t-1, u_{t-1}), posterior means."""
    apply = jax.jit(wm.apply, static_argnames="method")
    mean = np.asarray(apply(p, batch["h_post"], method=WorldModel.encode)[0]).reshape(T + 1, B, Z)
    onehot = jax.nn.one_hot(batch["actions"], A)
    pred = np.asarray(apply(p, jnp.asarray(mean[:-1]), onehot, method=WorldModel.prior)[0])
    return mean, pred  # [T+1, B, Z], [T, B, Z]: pred[t - 1] predicts mean[t]


def test_prior_error_and_still_baseline_metrics():
    wm, p = make_wm()
    batch = make_batch()
    k = 2
    mean, pred = _prior_one_step(wm, p, batch)
    valid = np.asarray(batch["valid"])
    _, _, m = forward(wm, p, batch, horizon=k, prior_input="mean")
    pairs = [(t, b) for t in range(1, T + 1) for b in range(B) if valid[t, b] and valid[t - 1, b]]
    want = np.mean([np.linalg.norm(pred[t - 1, b] - mean[t, b]) for t, b in pairs])
    np.testing.assert_allclose(m["prior_err"], want, rtol=1e-5)
    for i in range(1, k + 1):
        pairs = [
            (t, b) for t in range(T + 1 - i) for b in range(B) if valid[t, b] and valid[t + i, b]
        ]
        still = np.mean([np.linalg.norm(mean[t + i, b] - mean[t, b]) for t, b in pairs])
        size = np.mean([np.linalg.norm(mean[t + i, b]) for t, b in pairs])
        np.testing.assert_allclose(m[f"imagine_still_{i}"], still, rtol=1e-5)
        np.testing.assert_allclose(
            m[f"imagine_rel_err_{i}"], m[f"imagine_err_{i}"] / size, rtol=1e-5
        )


def test_prior_input_mean_trains_the_prior_on_what_rollouts_feed_it():
    wm, p = make_wm()
    batch = make_batch()
    mean, pred = _prior_one_step(wm, p, batch)
    # Zero prior noise: the prior's own sample is its mean, so rc_prior_latent compares the
    # latent decoder of pred[t - 1] with mean[t - 1], all computable here.
    quiet = jax.tree.map(lambda x: x, p)
    bias = quiet["params"]["prior_net"]["logvar"]["bias"]
    quiet["params"]["prior_net"]["logvar"]["bias"] = jnp.full_like(bias, -60.0)
    quiet["params"]["prior_net"]["logvar"]["kernel"] *= 0.0
    dec = jax.jit(wm.apply, static_argnames="method")
    rec = np.asarray(dec(quiet, jnp.asarray(pred), method=WorldModel.prior_decode)[0])
    valid = np.asarray(batch["valid"])
    mask = valid[1:] & valid[:-1]
    want = np.square(rec - mean[:-1])[mask].mean()
    by_key = [
        forward(wm, quiet, {**batch, "key": jax.random.key(s)}, prior_input="mean")[2]
        for s in (0, 1)
    ]
    for m in by_key:
        np.testing.assert_allclose(m["rc_prior_latent"], want, rtol=1e-4)
    # The paper's input is a posterior sample: the same term then depends on the noise.
    sampled = [
        forward(wm, quiet, {**batch, "key": jax.random.key(s)})[2]["rc_prior_latent"]
        for s in (0, 1)
    ]
    assert abs(float(sampled[0]) - float(sampled[1])) > 1e-3
    with pytest.raises(ValueError, match="prior_input"):
        forward(wm, p, batch, prior_input="median")


def test_residual_prior_adds_its_base_and_starts_at_nothing_changes():
    """``residual_prior``: the prior's mean is its base plus the same network's mean
    head. With that head's output zero, imagined latents stay where they start
    (imagine_err_i = imagine_still_i), and in the losses the prior reading a posterior
    *sample* still forecasts the posterior *mean* of t-1 (prior_err = the one-step
    "nothing changes" distance)."""
    wm, p = make_wm(residual_prior=True)
    plain, p_plain = make_wm()
    x, onehot = rand(B, Z), jax.nn.one_hot(jnp.arange(B * N).reshape(B, N) % A, A)
    got = wm.apply(p, x, onehot, method=WorldModel.prior)
    want = plain.apply(p_plain, x, onehot, method=WorldModel.prior)
    np.testing.assert_allclose(got[0] - x, want[0], rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(got[1], want[1])  # the log-variance is not residual

    still = jax.tree.map(lambda v: v, p)
    for name in ("kernel", "bias"):
        still["params"]["prior_net"]["mean"][name] *= 0.0
    batch = make_batch()
    _, _, m = forward(wm, still, batch, horizon=3)  # the paper's sampled prior input
    for i in (1, 2, 3):
        np.testing.assert_allclose(m[f"imagine_err_{i}"], m[f"imagine_still_{i}"], rtol=1e-5)
    mean, _ = _prior_one_step(wm, still, batch)
    valid = np.asarray(batch["valid"])
    pairs = [(t, b) for t in range(1, T + 1) for b in range(B) if valid[t, b] and valid[t - 1, b]]
    want = np.mean([np.linalg.norm(mean[t - 1, b] - mean[t, b]) for t, b in pairs])
    np.testing.assert_allclose(m["prior_err"], want, rtol=1e-5)


def test_an_untrained_residual_prior_forecasts_nothing_changes():
    """Its mean head starts at zero (init), so rollouts stay at their start latent."""
    wm = WorldModel(N, A, H, ZA, S, mlp_dim=M, residual_prior=True)
    p = jax.jit(wm.init)(jax.random.key(0), jnp.zeros((N, H)))
    batch = make_batch()
    latent0 = rand(B, Z)
    rolled = imagine(p, wm, q_fn, latent0, batch["h_online"][0], batch["avail"][0], 3)
    np.testing.assert_array_equal(rolled, jnp.broadcast_to(latent0, rolled.shape))
    plain = WorldModel(N, A, H, ZA, S, mlp_dim=M)
    q = jax.jit(plain.init)(jax.random.key(0), jnp.zeros((N, H)))
    assert float(jnp.abs(q["params"]["prior_net"]["mean"]["kernel"]).sum()) > 0  # the paper's
