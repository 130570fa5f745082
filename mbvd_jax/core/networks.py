"""Agent network, agent input builder, agent unroll and the VDN / QMIX mixers.

Axis order: time, then batch, then agents (`[T, B, n, ...]`); every function also
accepts any extra leading axes where stated as `...`.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np


class AgentRNN(nn.Module):
    """Per-agent recurrent Q network: Dense(H) -> ReLU -> GRUCell(H) -> Dense(A).

    `num_actions` is the head's width: K per joint times the joints per agent
    (one Q per action of each of the agent's slots, mbvd_jax/core/slots.py).

    Parameters are shared by all agents: agents are only a leading batch axis of
    `h` and `x`. Submodules are named in `setup` so that `q_values` reuses the
    exact head of `__call__` (the imagination rollout reads Q from decoded
    hidden states with it).
    """

    num_actions: int
    hidden_dim: int = 64

    def setup(self):
        self.encoder = nn.Dense(self.hidden_dim, name="encoder")
        self.gru = nn.GRUCell(features=self.hidden_dim, name="gru")
        self.head = nn.Dense(self.num_actions, name="head")

    def __call__(self, h: jax.Array, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        """One step. `h [..., H]`, `x [..., D]` -> `(h_new [..., H], q [..., A])`."""
        h_new, _ = self.gru(h, nn.relu(self.encoder(x)))
        return h_new, self.head(h_new)

    def q_values(self, h: jax.Array) -> jax.Array:
        """Q head only: `h [..., H]` -> `q [..., A]`."""
        return self.head(h)


def agent_inputs(obs: jax.Array, last_actions: jax.Array, num_actions: int) -> jax.Array:
    """Agent network input: obs ++ one-hot(last action) ++ one-hot(agent id).

    Args:
      obs: `[..., n, O]` float.
      last_actions: `[..., m]` int, one per action slot (`m = n * J`, agent-major;
        `m = n` with one joint per agent, mbvd_jax/core/slots.py); -1 means "no action
        yet" (t = 0) and maps to an all-zero one-hot, because `jax.nn.one_hot`
        zeroes out-of-range ids.
      num_actions: A, actions per slot.

    Returns:
      `[..., n, O + J * A + n]`, dtype of `obs`.
    """
    n = obs.shape[-2]
    act = jax.nn.one_hot(last_actions.astype(jnp.int32), num_actions, dtype=obs.dtype)
    act = act.reshape(*obs.shape[:-1], -1)  # an agent's slots side by side
    ids = jnp.broadcast_to(jnp.eye(n, dtype=obs.dtype), (*obs.shape[:-1], n))
    return jnp.concatenate([obs, act, ids], axis=-1)


def unroll_agent(
    module: AgentRNN,
    params,
    inputs: jax.Array,
    resets: jax.Array,
    h0: jax.Array,
    unroll: int = 1,
    remat: bool = False,
) -> tuple[jax.Array, jax.Array]:
    """Run the agent network over time with `lax.scan`.

    Args:
      module: the `AgentRNN`.
      params: its parameters.
      inputs: `[T, B, n, D]`.
      resets: `[T, B]` bool; True zeroes the hidden state before step t reads it
        (the first step of a new episode must not see the previous episode).
      h0: `[B, n, H]` hidden state before step 0.
      unroll: time steps per trip of the scan's loop (`lax.scan`'s `unroll`):
        the same results, fewer loop trips for the sequential chain of a
        whole-episode unroll.
      remat: recompute each step's activations in the backward pass instead of
        keeping them (`jax.checkpoint`): the same gradients, one more forward
        pass of compute, less memory (a QMIX update's scratch 1.31 -> 0.31 GB
        at the paper protocol, docs/benchmarks.md).

    Returns:
      `hs [T, B, n, H]` (hidden state after step t, the one that produced
      `qs[t]`) and `qs [T, B, n, A]`.
    """

    apply = jax.checkpoint(module.apply) if remat else module.apply

    def step(h, xs):
        x, reset = xs
        h = jnp.where(reset[..., None, None], jnp.zeros_like(h), h)
        h, q = apply(params, h, x)
        return h, (h, q)

    _, (hs, qs) = jax.lax.scan(step, h0, (inputs, resets), unroll=unroll)
    return hs, qs


def unroll_agent_pair(
    module: AgentRNN,
    params,
    target_params,
    inputs: jax.Array,
    h0: jax.Array,
    unroll: int = 1,
    remat: bool = False,
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Online and target agents over the same inputs in one scan, two carries.

    The learner's unroll of whole stored episodes (no resets: each batch row is one
    episode from its start). ``target_params`` are expected under ``stop_gradient``:
    the target carry then has no tangent and only the online half is differentiated.

    Args:
      inputs: `[T, B, n, D]`; h0: `[B, n, H]`; unroll, remat: as `unroll_agent`.

    Returns:
      `hs, qs, target_hs, target_qs`: `[T, B, n, H]` and `[T, B, n, A]` each.
    """
    apply = jax.checkpoint(module.apply) if remat else module.apply

    def step(carry, x):
        h, th = carry
        h, q = apply(params, h, x)
        th, tq = module.apply(target_params, th, x)
        return (h, th), (h, q, th, tq)

    _, (hs, qs, ths, tqs) = jax.lax.scan(step, (h0, h0), inputs, unroll=unroll)
    return hs, qs, ths, tqs


def hoisted_weights(params) -> dict:
    """The `AgentRNN`'s parameters as the hoisted unroll multiplies them.

    The GRU's three input kernels side by side (`wi [E, 3H]`, biases `bi [3H]`) and its
    three recurrent kernels side by side (`wh [H, 3H]`), gates in the order r, z, n of
    `flax.linen.GRUCell`, whose step `AgentRNN.__call__` is; `bhn [H]` is the bias of
    the n gate's recurrent product, which the reset gate scales. A pure re-arrangement:
    the parameters (and checkpoints) keep the module's layout.
    """
    p = params["params"]
    g = p["gru"]
    gates = ("r", "z", "n")
    return {
        "enc_w": p["encoder"]["kernel"],
        "enc_b": p["encoder"]["bias"],
        "wi": jnp.concatenate([g[f"i{x}"]["kernel"] for x in gates], axis=-1),
        "bi": jnp.concatenate([g[f"i{x}"]["bias"] for x in gates], axis=-1),
        "wh": jnp.concatenate([g[f"h{x}"]["kernel"] for x in gates], axis=-1),
        "bhn": g["hn"]["bias"],
        "head_w": p["head"]["kernel"],
        "head_b": p["head"]["bias"],
    }


def input_gates(w: dict, x: jax.Array) -> jax.Array:
    """The GRU's input side for every step at once: `x [..., D]` -> `[..., 3H]`."""
    return nn.relu(x @ w["enc_w"] + w["enc_b"]) @ w["wi"] + w["bi"]


def gru_recur(w: dict, h: jax.Array, gi: jax.Array) -> jax.Array:
    """One GRU step from its precomputed input side: `h [..., H]`, `gi [..., 3H]` -> `h`.

    The same arithmetic as `flax.linen.GRUCell` (r and z from the summed input and
    recurrent products; n from the input product plus r times the biased recurrent
    one), with the three recurrent products as one matrix product.
    """
    H = h.shape[-1]
    gh = h @ w["wh"]
    r = jax.nn.sigmoid(gi[..., :H] + gh[..., :H])
    z = jax.nn.sigmoid(gi[..., H : 2 * H] + gh[..., H : 2 * H])
    n = jnp.tanh(gi[..., 2 * H :] + r * (gh[..., 2 * H :] + w["bhn"]))
    return (1.0 - z) * n + z * h


def unroll_agent_hoisted(
    params,
    inputs: jax.Array,
    h0: jax.Array,
    unroll: int = 1,
    remat: bool = False,
    target_params=None,
):
    """`unroll_agent_pair` (or, without ``target_params``, `unroll_agent` without resets)
    with everything but the recurrence outside the time scan.

    The encoder, the GRU's input products and the Q head do not depend on the hidden
    state, so they run as one matrix product each over all `T x B x n` rows, and each
    trip of the scan keeps only the recurrent product and the gates: the sequential
    chain of an update's whole-episode unroll (and of its backward pass) is a few
    kernels a step instead of the cell's eight matrix products and their gradients.
    Same results as the cell's unroll up to rounding.

    Args:
      params: the `AgentRNN`'s parameters; target_params: a second set, carried beside
        it in the same scan (its carry has no tangent when under ``stop_gradient``).
      inputs: `[T, B, n, D]`; h0: `[B, n, H]`; unroll, remat: as `unroll_agent`
        (remat recomputes each step's gates in the backward pass).

    Returns:
      `(hs [T, B, n, H], qs [T, B, n, A])`, and with ``target_params`` also the target's
      `(target_hs, target_qs)` after them.
    """
    sets = [hoisted_weights(params)]
    if target_params is not None:
        sets.append(hoisted_weights(target_params))
    gis = tuple(input_gates(w, inputs) for w in sets)
    recur = jax.checkpoint(gru_recur) if remat else gru_recur

    def step(carry, gi):
        carry = tuple(recur(w, h, g) for w, h, g in zip(sets, carry, gi, strict=True))
        return carry, carry

    _, hs = jax.lax.scan(step, (h0,) * len(sets), gis, unroll=unroll)
    out = []
    for w, h in zip(sets, hs, strict=True):
        out += [h, h @ w["head_w"] + w["head_b"]]
    return tuple(out)


class VDNMixer(nn.Module):
    """Q_tot = sum of the agents' chosen Qs. No parameters; the state is ignored."""

    @nn.compact
    def __call__(self, agent_qs: jax.Array, state: jax.Array) -> jax.Array:
        """`agent_qs [..., n]`, `state [..., S]` -> `[...]`."""
        del state
        return jnp.sum(agent_qs, axis=-1)


def dense(features: int, fan_in: int, init: str, name: str) -> nn.Dense:
    """A Dense layer of ``fan_in`` inputs, initialised as ``init`` names.

    ``"pytorch"``: kernel and bias uniform in +-1/sqrt(fan_in), PyTorch's
    ``nn.Linear`` default (the PyMARL code behind the paper's numbers);
    ``"flax"``: Flax's default (LeCun normal kernel, zero bias), whose kernels
    have 3x the variance.
    """
    if init == "flax":
        return nn.Dense(features, name=name)
    if init != "pytorch":
        raise ValueError(f"unknown init {init!r}; valid: pytorch, flax")
    bound = 1.0 / np.sqrt(fan_in)
    return nn.Dense(
        features,
        kernel_init=nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform"),
        bias_init=lambda key, shape, dtype=jnp.float32: jax.random.uniform(
            key, shape, dtype, -bound, bound
        ),
        name=name,
    )


class QMixer(nn.Module):
    """QMIX monotonic mixer with state-conditioned hypernetworks.

    Monotonicity in every agent Q comes from the absolute value on both mixing
    weights (ELU is increasing); the biases are unconstrained.

    ``param_init`` (:func:`dense`): the two absolute-valued hypernetworks multiply, so
    the initial gain from the agents' Qs to Q_tot grows with the square of the
    kernels' scale. Measured on 4096 standard-normal states of size 17 and agent
    Qs of 6 agents: the mean over states of the sum over agents of dQ_tot/dQ_a
    is 5.8 under PyTorch's init and 38.6 under Flax's, whose QMIX on
    halfcheetah_6x1 then overestimated Q_tot by 50 or more from the first
    updates (docs/results.md).
    """

    embed_dim: int = 32
    hypernet_dim: int = 64
    param_init: str = "pytorch"

    @nn.compact
    def __call__(self, agent_qs: jax.Array, state: jax.Array) -> jax.Array:
        """`agent_qs [..., n]`, `state [..., S]` -> `q_tot [...]`."""
        n, e, hd, S = agent_qs.shape[-1], self.embed_dim, self.hypernet_dim, state.shape[-1]
        layer = lambda features, fan_in, name: dense(features, fan_in, self.param_init, name)
        w1 = layer(hd, S, "hyper_w1_0")(state)
        w1 = jnp.abs(layer(e * n, hd, "hyper_w1_1")(nn.relu(w1)))
        w1 = w1.reshape(*w1.shape[:-1], n, e)
        b1 = layer(e, S, "hyper_b1")(state)
        w2 = layer(hd, S, "hyper_w2_0")(state)
        w2 = jnp.abs(layer(e, hd, "hyper_w2_1")(nn.relu(w2)))
        v = layer(e, S, "hyper_b2_0")(state)
        b2 = layer(1, e, "hyper_b2_1")(nn.relu(v))[..., 0]
        hidden = nn.elu(jnp.einsum("...n,...ne->...e", agent_qs, w1) + b1)
        return jnp.sum(hidden * w2, axis=-1) + b2


MIXERS: dict[str, type[nn.Module]] = {"vdn": VDNMixer, "qmix": QMixer}


def make_mixer(name: str, **kwargs) -> nn.Module:
    """Build a mixer from `MIXERS` by name; extra kwargs go to its constructor."""
    if name not in MIXERS:
        raise ValueError(f"unknown mixer {name!r}; valid names: {sorted(MIXERS)}")
    return MIXERS[name](**kwargs)
