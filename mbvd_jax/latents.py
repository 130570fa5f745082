"""Real versus imagined latent states along one greedy episode, embedded with t-SNE.

``python -m mbvd_jax.latents --run DIR --out FILE.png`` draws the paper's
latent-space picture for a trained run: it restores the run's checkpoint,
plays one greedy episode with one run's online agent, encodes every real step
with the posterior (its mean: the *real* latents) and, from each real step,
rolls the prior k steps ahead exactly as the learner does (the *imagined*
latents). Both sets are embedded together by t-SNE, so imagined points that
land on the real trajectory mean the world model predicts where the episode
goes.

:func:`episode_latents` is the pure, jittable part; :func:`plot_latents` draws.
Only algorithms that train a world model (``mbvd``, ``qmix_ls``) have latents
to show.
"""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mbvd_jax import build
from mbvd_jax import config as C
from mbvd_jax.cli import (
    OneLineParser,
    UsageError,
    check_at_least,
    check_seed_index,
    prepare_output_file,
    prng_seed,
    run_main,
)
from mbvd_jax.core.algos import get_algo
from mbvd_jax.core.collect import collect
from mbvd_jax.core.learner import agent_forward, slot_avail, slot_q_fn, time_major, valid_states
from mbvd_jax.core.normalize import normalize

# Figure size in inches and resolution: the PNG is FIGSIZE * DPI pixels
# (saved without tight cropping, so the size does not depend on the data).
FIGSIZE = (7.0, 6.0)
DPI = 120


@struct.dataclass
class EpisodeLatents:
    """Latents of one greedy episode (``Z = n * z``, ``k`` the rollout horizon).

    Attributes:
      real: [T+1, Z] posterior mean of every state of the episode.
      imagined: [T+1, k, Z]; ``imagined[t, i - 1]`` is the latent of step ``t + i``
        imagined from ``real[t]`` (the learner's deterministic rollout).
      actions: [T, m] int32 greedy joint action taken at each step (one per slot).
      valid: [T+1] bool, state t was reached (rows past the episode's end are padding).
      ret: [] the episode's return.
    """

    real: jnp.ndarray
    imagined: jnp.ndarray
    actions: jnp.ndarray
    valid: jnp.ndarray
    ret: jnp.ndarray


def has_latents(algo: str) -> bool:
    """Whether ``algo`` trains a posterior and a prior (qmix_rs builds neither's losses)."""
    spec = get_algo(algo)
    return spec.aggregate is not None and spec.world_model


def episode_latents(trainer, ts, env, key) -> EpisodeLatents:
    """Play one greedy episode and compute its real and imagined latents.

    Args:
      trainer: the :class:`mbvd_jax.core.program.Trainer` of the run's config.
      ts: one run's ``TrainState`` (no run axis; the buffer is not read).
      env: the env to play (its ``episode_limit`` sets T).
      key: PRNG key of the episode.

    The agent pass and the encoder input follow the learner exactly (online
    hidden states start the rollouts; the posterior reads the target or the
    online hidden states as ``mbvd.posterior_input`` says), so these are the
    latents the mixer's aggregator was trained on.
    """
    from mbvd_jax.core.imagination import WorldModel, imagine

    learner = trainer.learner
    if learner.world_model is None or not learner.algo.world_model:
        raise ValueError("this algorithm trains no world model; it has no latents")
    agent_params = ts.params["agent"]
    episode, stats = collect(env, learner.agent, agent_params, ts.norm, 0.0, key, 1)
    episode = time_major(episode)  # batch of one: [T+1, 1, ...]
    obs_states = normalize(ts.norm, episode.state)  # the agents' (observed) states
    actions = episode.actions.astype(jnp.int32)
    hs, _, target_hs, _ = agent_forward(
        learner, agent_params, ts.target_params["agent"], obs_states, actions
    )
    h_post = target_hs if learner.posterior_input == "target" else hs

    wm, wm_params = learner.world_model, ts.params["world_model"]
    mean, _ = wm.apply(wm_params, h_post, method=WorldModel.encode)
    real = mean.reshape((*mean.shape[:-2], wm.joint_latent_dim))
    avail = slot_avail(learner, episode.avail, hs.shape[:-2])
    q_fn = slot_q_fn(learner, agent_params)
    seq = imagine(wm_params, wm, q_fn, real, hs, avail, learner.horizon)  # [k+1, T+1, 1, Z]
    return EpisodeLatents(
        real=real[:, 0],
        imagined=jnp.swapaxes(seq[1:, :, 0], 0, 1),
        actions=actions[:, 0],
        valid=valid_states(episode.filled)[:, 0],
        ret=stats.ret[0],
    )


def imagination_errors(lat: EpisodeLatents) -> np.ndarray:
    """Mean distance ``|imagined[t, i-1] - real[t+i]|`` per horizon i = 1..k (NaN: no pair)."""
    real, imagined = np.asarray(lat.real), np.asarray(lat.imagined)
    length = int(np.asarray(lat.valid).sum()) - 1
    out = []
    for i in range(1, imagined.shape[1] + 1):
        if length - i < 0:
            out.append(np.nan)
            continue
        d = imagined[: length - i + 1, i - 1] - real[i : length + 1]
        out.append(float(np.linalg.norm(d, axis=-1).mean()))
    return np.asarray(out)


def tsne_embed(real: np.ndarray, imagined: np.ndarray, seed: int = 0):
    """Embed ``real [L, Z]`` and ``imagined [L, k, Z]`` in one t-SNE map.

    Returns ``(real_2d [L, 2], imagined_2d [L, k, 2])``. One map for both sets,
    so distances between a real and an imagined point are comparable.
    """
    try:
        from sklearn.manifold import TSNE
    except ImportError:
        raise UsageError(
            "the t-SNE picture needs scikit-learn: pip install 'mbvd_jax[latents]'"
        ) from None
    L, k, Z = imagined.shape
    points = np.concatenate([real, imagined.reshape(L * k, Z)]).astype(np.float64)
    if len(points) < 3:
        raise UsageError(f"the episode has {L} real states; t-SNE needs at least 3 points")
    # sklearn needs perplexity < number of points; 30 is its default for larger sets.
    perplexity = float(min(30.0, max(1.0, (len(points) - 1) / 3)))
    emb = TSNE(
        n_components=2, perplexity=perplexity, init="pca", learning_rate="auto", random_state=seed
    ).fit_transform(points)
    return emb[:L], emb[L:].reshape(L, k, 2)


def plot_latents(lat: EpisodeLatents, path: str | Path, title: str = "") -> Path:
    """Draw the t-SNE map of one episode's real and imagined latents to a PNG."""
    from matplotlib.collections import LineCollection
    from matplotlib.figure import Figure

    valid = np.asarray(lat.valid)
    L = int(valid.sum())
    real, imagined = np.asarray(lat.real)[:L], np.asarray(lat.imagined)[:L]
    real_2d, imag_2d = tsne_embed(real, imagined)
    k = imagined.shape[1]

    fig = Figure(figsize=FIGSIZE, dpi=DPI)
    ax = fig.add_subplot()
    # Each imagined rollout is drawn as a faint branch leaving the real state it started from.
    branches = np.concatenate([real_2d[:, None], imag_2d], axis=1)
    ax.add_collection(
        LineCollection(list(branches), colors="tab:orange", alpha=0.25, linewidths=0.6)
    )
    ax.scatter(
        imag_2d[..., 0].ravel(),
        imag_2d[..., 1].ravel(),
        marker="x",
        s=14,
        color="tab:orange",
        alpha=0.8,
        label=f"imagined (1..{k} steps ahead)",
    )
    ax.plot(
        real_2d[:, 0],
        real_2d[:, 1],
        "-o",
        color="tab:blue",
        ms=3,
        lw=0.8,
        label="real (posterior mean), in time order",
    )
    ax.scatter(*real_2d[0], marker="*", s=120, color="black", zorder=3, label="start")
    ax.set_xlabel("t-SNE 1")
    ax.set_ylabel("t-SNE 2")
    ax.legend(loc="best", fontsize=8)
    if title:
        ax.set_title(title, fontsize=9)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")
    return path


def build_parser() -> OneLineParser:
    p = OneLineParser(
        prog="python -m mbvd_jax.latents",
        description="t-SNE of real versus imagined latent states along one greedy episode "
        "of a trained mbvd or qmix_ls run.",
    )
    p.add_argument("--run", required=True, help="run directory (holds config.yaml, checkpoints/)")
    p.add_argument("--out", required=True, help="PNG file to write")
    p.add_argument(
        "--step", type=int, help="checkpoint env step (default: the newest that can be read)"
    )
    p.add_argument(
        "--seed-index",
        type=int,
        default=0,
        help="which run of the run directory (sweep points x seeds, in order)",
    )
    p.add_argument(
        "--episode-steps",
        type=int,
        help="steps of the episode (default: the run's env.episode_limit)",
    )
    p.add_argument("--episode-seed", type=prng_seed, default=0, help="PRNG seed of the episode")
    return p


def read_config(run_dir: Path) -> C.Config:
    """The saved config of a run directory, refused unless its algorithm has latents."""
    cfg = build.load_run_config(run_dir)
    if not has_latents(cfg.algo):
        raise UsageError(
            f"algorithm {cfg.algo!r} trains no world model, so it has no latents "
            "(use a mbvd or qmix_ls run)"
        )
    return cfg


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    run_dir = Path(args.run)
    check_at_least("--step", args.step, 0)
    if not args.out.lower().endswith(".png"):
        raise UsageError(f"--out must name a .png file, got {args.out}")
    prepare_output_file(args.out, "--out")
    cfg = read_config(run_dir)
    check_seed_index(args.seed_index, C.run_count(cfg))
    play_cfg = cfg
    if args.episode_steps is not None:
        play_cfg = C.with_values(
            cfg, {"env.episode_limit": args.episode_steps}, {"env.episode_limit": "--episode-steps"}
        )
    # Parameters and normaliser do not depend on the episode length, so the
    # trainer of the saved config can be built on the env that plays; the
    # replay buffer, whose shape does, is not restored.
    env, trainer = build.build(cfg, build.make_env(play_cfg))
    step, ts = build.restore(run_dir, cfg, trainer, args.step)
    one = jax.tree.map(lambda x: x[args.seed_index], ts)
    fn = jax.jit(lambda s, key: episode_latents(trainer, s, env, key))
    lat = jax.device_get(fn(one, jax.random.key(args.episode_seed)))
    if trainer.learner.per_run_horizon:
        # A sweep of mbvd.horizon imagines its largest; this run aggregated its own k.
        lat = lat.replace(imagined=lat.imagined[:, : int(one.hp.horizon)])
    run = trainer.runs[args.seed_index]
    errs = ", ".join(f"{e:.3g}" for e in imagination_errors(lat))
    title = (
        f"{cfg.env.name} {cfg.algo}, step {step}, run {args.seed_index} (seed {run.seed})\n"
        f"return {float(lat.ret):.1f} over {int(lat.valid.sum()) - 1} steps; "
        f"imagination error by horizon: {errs}"
    )
    path = plot_latents(lat, args.out, title)
    print(f"wrote {path}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
