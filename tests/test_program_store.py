"""Stored programs (``run.program_store``): the same numbers as the traced chunk, found
again by a later trainer, and exported afresh whenever anything that shapes them changes."""

import jax
import numpy as np
import pytest
from toy_env import CoordinationGame

from mbvd_jax import build, program_store
from mbvd_jax import config as C
from mbvd_jax.checkpoint import to_saveable


def toy_config(folder, **train):
    return C.from_dict(
        {
            "algo": "qmix",  # the store is the same for every algorithm; QMIX compiles quickest
            "env": {"episode_limit": 4},
            "train": {"seeds": 2, "buffer_size": 16, "batch_size": 4, **train},
            "run": {
                "log_every": 8,
                "eval_episodes": 2,
                "compile_cache": str(folder),
                "program_store": True,
                "devices": 1,
            },
        }
    )


def trainer_of(cfg):
    _, trainer = build.build(cfg, env=CoordinationGame(episode_limit=4))
    return trainer


def flat(tree):
    return [np.asarray(x) for x in jax.tree.leaves(jax.device_get(to_saveable(tree)))]


def two_chunks(trainer):
    """The state and metrics after a chunk and a chunk with an evaluation beside it."""
    ts = trainer.init()
    ts, m1 = trainer.chunk(ts)
    keys = jax.random.split(jax.random.key(5), len(trainer.runs))
    ts, m2, played = trainer.chunk_eval(ts, keys, np.bool_(True))
    return flat(ts) + flat((m1, m2, played))


def test_stored_programs_give_the_traced_numbers_and_are_found_again(tmp_path):
    cfg = toy_config(tmp_path)
    traced = trainer_of(C.with_values(cfg, {"run.program_store": False}))
    assert not isinstance(traced.chunk, program_store.StoredProgram)
    expected = two_chunks(traced)

    first = trainer_of(cfg)  # exports both programs
    got = two_chunks(first)
    assert (first.chunk.load, first.chunk_eval.load) == ("exported", "exported")
    stored = sorted(p.name.split("-")[0] for p in (tmp_path / "programs").glob("*.bin"))
    assert stored == ["chunk", "chunk_eval"]
    again = trainer_of(cfg)  # a later trainer (a later process): no trace, same numbers

    def untraceable(*args):
        raise AssertionError("a loaded program traces nothing")

    again.chunk.fn = again.chunk_eval.fn = untraceable
    got_again = two_chunks(again)
    assert (again.chunk.load, again.chunk_eval.load) == ("loaded", "loaded")
    for a, b, c in zip(expected, got, got_again, strict=True):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, c)


def test_a_changed_program_is_exported_afresh(tmp_path, monkeypatch):
    cfg = toy_config(tmp_path)
    ts = jax.eval_shape(trainer_of(cfg).init)
    record, sig = C.config_record(cfg), program_store.signature((ts,))
    key = program_store.program_key("chunk", record, sig)
    assert key == program_store.program_key("chunk", record, sig)
    # Another config, other argument shapes, other sources: another program.
    other = C.config_record(toy_config(tmp_path, lr=1e-3))
    assert program_store.program_key("chunk", other, sig) != key
    fewer = jax.eval_shape(trainer_of(toy_config(tmp_path, seeds=1)).init)
    assert program_store.program_key("chunk", record, program_store.signature((fewer,))) != key
    longer = C.config_record(C.with_values(cfg, {"run.log_every": 16}))
    assert program_store.program_key("chunk", longer, sig) != key
    # The host loop's fields shape no program: a resume with more steps finds it.
    host = C.with_values(cfg, {"train.total_steps": 10**7, "run.tensorboard": False})
    assert program_store.program_key("chunk", C.config_record(host), sig) == key
    monkeypatch.setattr(program_store, "source_digest", lambda: "edited sources")
    assert program_store.program_key("chunk", record, sig) != key


def test_each_argument_shape_gets_its_own_program(tmp_path):
    traces = []

    def twice(x):
        traces.append(x.shape)
        return {"y": 2 * x}

    double = program_store.StoredProgram(twice, "double", tmp_path, {})
    assert float(double(np.float32(3.0))["y"]) == 6.0
    assert traces == [()]  # exporting traces it once, its output's tree included
    np.testing.assert_array_equal(double(np.arange(3, dtype=np.float32))["y"], [0, 2, 4])
    assert float(double(np.float32(4.0))["y"]) == 8.0
    assert len(list(tmp_path.glob("double-*.bin"))) == 2 and traces == [(), (3,)]


def test_an_unreadable_store_is_exported_again_and_a_failed_export_traces(tmp_path, capsys):
    cfg = toy_config(tmp_path)
    trainer = trainer_of(cfg)
    ts = trainer.init()
    trainer.chunk(ts)
    (path,) = (tmp_path / "programs").glob("chunk-*.bin")
    path.write_bytes(b"torn")
    again = trainer_of(cfg)
    again.chunk(again.init())
    assert again.chunk.load == "exported" and path.read_bytes() != b"torn"

    # A function that cannot be exported runs traced, with a one-line note.
    unexportable = program_store.StoredProgram(
        jax.jit(lambda s: jax.pure_callback(lambda v: v, s, s)), "callback", tmp_path, {}
    )
    assert float(unexportable(np.float32(2.0))) == 2.0
    assert unexportable.load == "traced"
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("note: run.program_store: callback not stored")


def test_store_folder_follows_the_compile_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert program_store.store_folder("none") is None
    assert program_store.store_folder("auto") == tmp_path / "mbvd_jax" / "jax_cache" / "programs"
    assert program_store.store_folder("/x/cache") == program_store.Path("/x/cache/programs")
    # Off by default, and off where the cache is off.
    plain = trainer_of(C.from_dict({"env": {"episode_limit": 4}}))
    assert not isinstance(plain.chunk, program_store.StoredProgram)
    cfg = toy_config("none")
    assert not isinstance(trainer_of(cfg).chunk, program_store.StoredProgram)


@pytest.mark.slow  # through the loop with a resume, ~25 s on 2 cores: run with -m slow
def test_training_with_stored_programs_logs_what_traced_training_logs(tmp_path):
    """Through the loop: fused evaluations, chunks fed their own outputs, and a resume
    from a checkpoint (restored leaves into the stored program) log the same rows."""
    import csv

    from mbvd_jax.loop import train
    from mbvd_jax.train import prepare_run_dir

    def run_dir(cfg, name):
        return prepare_run_dir(cfg, str(tmp_path / name), resume=False, overwrite=False)

    def rows(run_dir):
        with (run_dir / "metrics.csv").open() as f:
            return [
                {k: v for k, v in r.items() if k not in ("sps", "wall_time")}
                for r in csv.DictReader(f)
            ]

    def config(store, folder):
        cfg = toy_config(folder)
        values = {
            "run.program_store": store,
            "run.fused_eval": True,
            "run.eval_every": 16,
            "run.save_every": 16,
            "run.progress": False,
            "run.tensorboard": False,
            "train.total_steps": 48,
        }
        return C.with_values(cfg, values)

    env = CoordinationGame(episode_limit=4)
    plain = config(False, tmp_path / "a")
    traced = train(plain, run_dir(plain, "traced"), env=env)
    cfg = config(True, tmp_path / "b")
    stored = train(cfg, run_dir(cfg, "stored"), env=env)
    assert rows(tmp_path / "stored") == rows(tmp_path / "traced")
    # The loop ran the stored program (with fused evaluations it calls chunk_eval only).
    assert [p.name.split("-")[0] for p in (tmp_path / "b" / "programs").glob("*.bin")] == [
        "chunk_eval"
    ]
    assert len(rows(tmp_path / "traced")) >= 6
    for a, b in zip(flat(traced.state), flat(stored.state), strict=True):
        np.testing.assert_array_equal(a, b)
    # Half the run, then a resume in a "later process": the stored programs are loaded
    # and run on the checkpoint's leaves.
    train(cfg, run_dir(cfg, "halves"), env=env, max_chunks=2)
    trainer = trainer_of(cfg)
    resumed = train(cfg, tmp_path / "halves", env=env, trainer=trainer, resume=True)
    assert trainer.chunk_eval.load == "loaded"
    for a, b in zip(flat(traced.state), flat(resumed.state), strict=True):
        np.testing.assert_array_equal(a, b)
