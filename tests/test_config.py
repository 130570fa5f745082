"""Config loading: strict keys, types, bounds, dotted overrides and sweeps."""

import re

import pytest

from mbvd_jax import config as C
from mbvd_jax.cli import CONFIG_DIR, assemble_config


def test_default_yaml_is_in_sync_and_documents_every_field():
    text = (CONFIG_DIR / "default.yaml").read_text()
    assert text == C.default_yaml()
    assert C.from_dict(C.load_yaml(CONFIG_DIR / "default.yaml")) == C.Config()
    # Every field is written (in its section) with its help on the line above.
    comment_of, section, above = {}, None, ""
    for row in text.splitlines():
        m = re.fullmatch(r"(  )?(\w+):(.*)", row)
        if m and not m[1] and m[3].startswith("  # "):
            section = m[2]  # a section header, "env:  # scenario"
        elif m:
            comment_of[f"{section}.{m[2]}" if m[1] else m[2]] = above
        above = row
    for line in C.describe():
        dotted, rest = line.split(" ", 1)
        help_text = rest.split(": ", 1)[1]
        assert comment_of[dotted].lstrip().startswith(f"# {help_text}"), dotted
    # A hand-written excerpt: comment, choices and sweepability notes, value.
    assert (
        "mbvd:  # imagination\n  # imagined rollout horizon k (fixed mode; swept, every run "
        "imagines the sweep's largest k and aggregates its own first k steps, as a rollout of "
        "k would) (sweepable)\n  horizon: 3\n" in text
    )
    assert "  # KL balancing: weight of the posterior side (sweepable)\n  kl_alpha: 0.3\n" in text
    assert "  # hidden states the posterior encodes (one of target, online)\n" in text
    assert "# algorithm (see `mbvd_jax.core.algos.ALGOS`)\nalgo: mbvd\n" in text


def _leaves(data: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in data.items():
        if isinstance(value, dict) and key != "sweep":
            out.update(_leaves(value, f"{prefix}{key}."))
        else:
            out[prefix + key] = value
    return out


def test_every_preset_sets_what_it_says_and_changes_the_defaults():
    """Each config file loads (no stale key), every value it writes is the loaded
    config's (none dropped or rewritten, numbers up to type), and each preset changes
    at least one default: a preset that repeats the defaults carries no information."""
    defaults = _leaves(C.to_dict(C.Config()))
    for path in sorted(CONFIG_DIR.rglob("*.yaml")):
        written = _leaves(C.load_yaml(path))
        loaded = _leaves(C.to_dict(C.from_dict(C.load_yaml(path))))
        for key, value in written.items():
            assert loaded[key] == value, (path.name, key)
        if path.parent.name == "presets":
            assert any(defaults[k] != v for k, v in written.items()), path.name


@pytest.mark.parametrize(
    "data, needle",
    [
        ({"train": {"lrr": 1}}, "unknown key train.lrr"),
        ({"bogus": 1}, "unknown key bogus"),
        ({"train": {"lr": 0.0}}, "train.lr: must be > 0"),
        ({"train": {"lr": -1e-3}}, "train.lr: must be > 0"),
        ({"train": {"batch_size": 0}}, "train.batch_size: must be >= 1"),
        ({"train": {"seeds": -2}}, "train.seeds: must be >= 1"),
        ({"train": {"buffer_size": 1.5}}, "train.buffer_size: expected an integer"),
        ({"train": {"normalize": "yes"}}, "train.normalize: expected true or false"),
        ({"mbvd": {"posterior_input": "both"}}, "mbvd.posterior_input: 'both' is not one of"),
        ({"algo": "dqn"}, "unknown algorithm 'dqn'"),
        ({"train": {"eps_start": 0.1, "eps_finish": 0.5}}, "eps_finish must not exceed"),
        ({"train": {"batch_size": 64, "buffer_size": 32}}, "batch_size must not exceed"),
        ({"env": 3}, "env: expected a mapping"),
        ({"train": {"seeds": 4, "update_group": 3}}, "update_group=3 does not divide the 4 runs"),
        (  # the runs are sweep points x seeds: 4 here
            {"train": {"seeds": 2, "update_group": 3}, "sweep": {"train.lr": [1e-3, 1e-4]}},
            "update_group=3 does not divide the 4 runs",
        ),
        ({"train": {"seed": 2**32 - 2**16 - 1, "seeds": 2}}, "train.seed + train.seeds must not"),
        ({"train": {"seed": 2**32}}, "train.seed: must be <= 4294901759"),
        ({"train": {"buffer_size": 2**31}}, "train.buffer_size: must be <= 2147483647"),
        ({"train": {"rms_decay": 1.01}}, "train.rms_decay: must be <= 1.0"),
        ({"sweep": {"train.gamma": [0.9, 1.2]}}, "train.gamma: must be <= 1.0"),
        ({"mbvd": {"max_horizon": 0}}, "mbvd.max_horizon: must be >= 1, got 0"),
        ({"mbvd": {"horizon_mode": "auto"}}, "mbvd.horizon_mode: 'auto' is not one of fixed"),
        ({"mbvd": {"horizon_estimate": "dropout"}}, "mbvd.horizon_estimate: 'dropout' is not"),
        ({"mbvd": {"horizon_target": 0.5}}, "mbvd.horizon_target: must be >= 1.0"),
        ({"mbvd": {"ensemble_size": 1}}, "mbvd.ensemble_size: must be >= 2"),
        (  # the default target, 3, is more than 2 steps
            {"mbvd": {"horizon_mode": "adaptive", "max_horizon": 2}},
            "mbvd.horizon_target must not exceed mbvd.max_horizon (2), got 3.0",
        ),
        (
            {"mbvd": {"horizon_mode": "adaptive"}, "sweep": {"mbvd.horizon_target": [2, 9]}},
            "got 9.0 (at sweep point {'mbvd.horizon_target': 9.0})",
        ),
        (
            {"algo": "qmix_ls", "mbvd": {"horizon_mode": "adaptive"}},
            "mbvd.horizon_mode=adaptive cuts imagined rollouts; algo qmix_ls imagines none",
        ),
        (
            {
                "mbvd": {
                    "prior_residual": True,
                    "horizon_mode": "adaptive",
                    "horizon_estimate": "ensemble",
                }
            },
            "mbvd.prior_residual: the ensemble's extra mean heads predict the latent itself",
        ),
    ],
)
def test_bad_values_name_the_field(data, needle):
    with pytest.raises(C.ConfigError) as err:
        C.from_dict(data)
    assert needle in str(err.value)
    assert "\n" not in str(err.value)


def test_bounds_accept_their_edges():
    """The largest seeds, a group that divides sweep points x seeds, gamma 1."""
    cfg = C.from_dict({"train": {"seed": C.SEED_LIMIT - 2, "seeds": 2, "gamma": 1.0}})
    assert cfg.train.seed == 2**32 - 2**16 - 2 and cfg.train.gamma == 1.0
    swept = {"train": {"seeds": 2, "update_group": 4}, "sweep": {"train.lr": [1e-3, 1e-4]}}
    assert C.run_count(C.from_dict(swept)) == 4
    assert C.from_dict({"train": {"total_steps": 2**31 - 1}}).train.total_steps == 2**31 - 1
    # The adaptive horizon's target may reach max_horizon; fixed mode ignores both.
    adaptive = {"horizon_mode": "adaptive", "max_horizon": 4, "horizon_target": 4}
    assert C.from_dict({"mbvd": adaptive}).mbvd.rollout_steps == 4
    assert C.from_dict({"mbvd": {"max_horizon": 1}}).mbvd.rollout_steps == 3


def test_dotted_set_and_precedence(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("train:\n  lr: 0.001\n  gamma: 0.9\n")
    cfg = assemble_config(
        env_name="hopper_3x1",
        algo="qmix",
        config_files=[str(f)],
        sets=["train.gamma=0.95", "env.episode_limit=100"],
        sweeps=[],
        extra={"train.seeds": 4},
    )
    assert cfg.algo == "qmix" and cfg.env.name == "hopper_3x1"
    assert cfg.train.lr == 0.001 and cfg.train.gamma == 0.95
    assert cfg.env.episode_limit == 100 and cfg.train.seeds == 4


def test_config_files_merge_in_order(tmp_path):
    """Two --config files: the second overrides the first field by field, not wholesale."""
    first, second = tmp_path / "a.yaml", tmp_path / "b.yaml"
    first.write_text("env:\n  episode_limit: 20\ntrain:\n  total_steps: 200\n  lr: 0.001\n")
    second.write_text("algo: mbvd\nmbvd:\n  td_through_prior: false\ntrain:\n  lr: 0.002\n")
    cfg = assemble_config(
        env_name="hopper_3x1",
        algo=None,
        config_files=[str(first), str(second)],
        sets=[],
        sweeps=[],
        extra={},
    )
    assert cfg.env.episode_limit == 20 and cfg.train.total_steps == 200
    assert cfg.train.lr == 0.002 and cfg.mbvd.td_through_prior is False


def test_set_unknown_key_is_refused():
    with pytest.raises(C.ConfigError, match=r"unknown key train\.nope"):
        C.parse_assignment("train.nope=1")
    with pytest.raises(C.ConfigError, match="section"):
        C.parse_assignment("train=1")


def test_malformed_yaml(tmp_path):
    f = tmp_path / "bad.yaml"
    f.write_text("train: [1, 2\n")
    with pytest.raises(C.ConfigError, match="malformed YAML"):
        C.load_yaml(f)
    with pytest.raises(C.ConfigError, match="not found"):
        C.load_yaml(tmp_path / "missing.yaml")


def test_sweep_points_and_refusal_of_shape_fields():
    cfg = assemble_config(
        env_name=None,
        algo=None,
        config_files=[],
        sets=[],
        sweeps=["train.lr=1e-4,5e-4", "mbvd.kl_alpha=0.3,0.5,0.7"],
        extra={},
    )
    points = C.sweep_points(cfg)
    assert len(points) == 6
    assert {p["train.lr"] for p in points} == {1e-4, 5e-4}
    assert C.run_count(cfg) == 6 * C.Config().train.seeds
    assert C.run_count(C.replace_dotted(cfg, "train.seeds", 3)) == 18
    with pytest.raises(C.ConfigError, match=r"cannot be swept.*changes shapes"):
        assemble_config(
            env_name=None,
            algo=None,
            config_files=[],
            sets=[],
            sweeps=["model.hidden_dim=32,64"],
            extra={},
        )
    with pytest.raises(C.ConfigError, match=r"train\.lr: must be > 0"):
        assemble_config(
            env_name=None,
            algo=None,
            config_files=[],
            sets=[],
            sweeps=["train.lr=1e-4,0"],
            extra={},
        )
    with pytest.raises(C.ConfigError, match="kl_alpha must be in"):
        assemble_config(
            env_name=None,
            algo=None,
            config_files=[],
            sets=[],
            sweeps=["mbvd.kl_alpha=0.5,1.5"],
            extra={},
        )


def test_resolved_config_round_trips():
    cfg = assemble_config(
        env_name="walker2d_6x1",
        algo="vdn",
        config_files=[],
        sets=["train.lr=0.002"],
        sweeps=["train.gamma=0.9,0.99"],
        extra={},
    )
    assert C.from_dict(C.to_dict(cfg)) == cfg


def test_a_field_added_since_a_checkpoint_agrees_at_its_default():
    """A record saved before mbvd.prior_residual existed resumes with the default
    (the earlier behaviour), and is refused with anything else."""
    saved = C.config_record(C.Config())
    del saved["mbvd"]["prior_residual"]
    assert C.config_difference(saved, C.Config()) is None
    other = C.from_dict({"mbvd": {"prior_residual": True}})
    assert C.config_difference(saved, other).startswith("mbvd.prior_residual: '(absent)'")
    # A field the saved record has and the config lacks is still a difference.
    saved = C.config_record(C.Config())
    saved["mbvd"]["retired_field"] = 1
    assert C.config_difference(saved, C.Config()).startswith("mbvd.retired_field: 1")
