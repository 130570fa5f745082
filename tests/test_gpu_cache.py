"""benchmarks/gpu_cache.sh: the compile cache packed after a GPU call comes back whole."""

import os
import shutil
import subprocess
import time
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parent.parent / "benchmarks" / "gpu_cache.sh"

pytestmark = pytest.mark.skipif(
    not (shutil.which("bash") and shutil.which("xz")), reason="needs bash and xz"
)


def script_call(command, tree, **env):
    """``command`` run in ``tree`` with the script sourced and ``env`` set; its output."""
    done = subprocess.run(
        ["bash", "-c", f"source {SCRIPT}; {command}"],
        cwd=tree,
        env={**os.environ, **env},
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 0, done.stderr
    return done.stdout


def cache_call(function, tree, cache, out, cap_mib=30):
    return script_call(
        function, tree, JAX_CACHE=str(cache), OUT=str(out), JAX_CACHE_CAP_MIB=str(cap_mib)
    )


def entries(cache):
    return {
        p.relative_to(cache).as_posix(): p.read_bytes() for p in cache.rglob("*") if p.is_file()
    }


def fill(cache, files):
    for name, data in files.items():
        (cache / name).parent.mkdir(parents=True, exist_ok=True)
        (cache / name).write_bytes(data)


def carried_in(tree, out, cache, files):
    """``files`` compiled in ``cache``, packed by a call into ``out`` and brought back."""
    fill(cache, files)
    cache_call("save_compile_cache", tree, cache, out)
    bring_back(out, tree)


def bring_back(out, tree):
    """What the caller does with a call's files: they replace .xla_cache/."""
    shutil.rmtree(tree / ".xla_cache", ignore_errors=True)
    (tree / ".xla_cache").mkdir(parents=True)
    for part in sorted(out.glob("jax_cache.tar.xz.*")):
        shutil.move(part, tree / ".xla_cache" / part.name)


def test_a_packed_cache_unpacks_to_the_same_entries(tmp_path):
    tree, out = tmp_path / "tree", tmp_path / "out"
    tree.mkdir(), out.mkdir()
    files = {"jit_chunk-abc": os.urandom(3 << 20), "sub/jit_eval-def": b"x" * 1000}
    fill(tmp_path / "gpu1", files)
    assert "2 entries" in cache_call("save_compile_cache", tree, tmp_path / "gpu1", out)
    # Parts of at most 15 MiB each: 3 MiB of random bytes make one.
    assert [p.name for p in out.iterdir()] == ["jax_cache.tar.xz.0"]
    bring_back(out, tree)
    said = cache_call("restore_compile_cache", tree, tmp_path / "gpu2", out)
    assert "2 entries restored" in said
    assert entries(tmp_path / "gpu2") == files


def test_no_carried_cache_restores_nothing(tmp_path):
    tree = tmp_path / "tree"
    tree.mkdir()
    assert cache_call("restore_compile_cache", tree, tmp_path / "gpu", tmp_path) == ""
    assert not (tmp_path / "gpu").exists()


def test_past_the_cap_only_this_calls_entries_are_packed(tmp_path):
    tree, out = tmp_path / "tree", tmp_path / "out"
    tree.mkdir(), out.mkdir()
    old = {"old-entry": os.urandom(700 << 10)}
    carried_in(tree, out, tmp_path / "gpu1", old)
    cache_call("restore_compile_cache", tree, tmp_path / "gpu2", out)
    time.sleep(1.1)  # file times have a resolution of a second on some file systems
    new = {"new-entry": os.urandom(600 << 10)}
    fill(tmp_path / "gpu2", new)
    # Both together pass a cap of 1 MiB; the new one alone does not.
    assert "1 entries" in cache_call("save_compile_cache", tree, tmp_path / "gpu2", out, 1)
    bring_back(out, tree)
    cache_call("restore_compile_cache", tree, tmp_path / "gpu3", out)
    assert entries(tmp_path / "gpu3") == new


def test_a_cache_past_the_cap_on_its_own_is_not_saved(tmp_path):
    tree, out = tmp_path / "tree", tmp_path / "out"
    tree.mkdir(), out.mkdir()
    fill(tmp_path / "gpu", {"big": os.urandom(1200 << 10)})
    said = cache_call("save_compile_cache", tree, tmp_path / "gpu", out, 1)
    assert "over the 1 MiB that may come back; not saved" in said
    assert list(out.iterdir()) == []


def merge_call(tree, returned, cap_mib=40):
    return script_call(f"merge_compile_cache {returned}", tree, CARRY_CACHE_MIB=str(cap_mib))


def carried(tree, tmp_path, name):
    """The entries a next call would restore from the tree's .xla_cache/."""
    cache_call("restore_compile_cache", tree, tmp_path / name, tmp_path)
    return entries(tmp_path / name)


def test_a_merge_keeps_the_carried_entries_and_the_returned_ones(tmp_path):
    tree, out = tmp_path / "tree", tmp_path / "out"
    tree.mkdir(), out.mkdir()
    carried_before = {"h200-chunk": os.urandom(100 << 10), "shared": b"old"}
    carried_in(tree, out, tmp_path / "gpu1", carried_before)
    returned = {"h100-chunk": os.urandom(100 << 10), "shared": b"new"}
    fill(tmp_path / "gpu2", returned)
    cache_call("save_compile_cache", tree, tmp_path / "gpu2", out)
    assert "3 entries" in merge_call(tree, out)
    # An entry in both is the returned call's.
    assert carried(tree, tmp_path, "gpu3") == {**carried_before, **returned}


def test_a_merge_past_the_cap_drops_the_oldest_entries(tmp_path):
    tree, out = tmp_path / "tree", tmp_path / "out"
    tree.mkdir(), out.mkdir()
    old = {"old-entry": os.urandom(600 << 10)}
    fill(tmp_path / "gpu1", old)
    os.utime(tmp_path / "gpu1" / "old-entry", (1e9, 1e9))
    cache_call("save_compile_cache", tree, tmp_path / "gpu1", out)
    bring_back(out, tree)
    new = {"new-entry": os.urandom(600 << 10)}
    fill(tmp_path / "gpu2", new)
    cache_call("save_compile_cache", tree, tmp_path / "gpu2", out)
    # Random bytes do not compress: both pass 1 MiB, the newer alone does not.
    assert "1 entries" in merge_call(tree, out, cap_mib=1)
    assert carried(tree, tmp_path, "gpu3") == new


def test_a_merge_with_nothing_returned_keeps_the_carried_cache(tmp_path):
    tree, out = tmp_path / "tree", tmp_path / "out"
    tree.mkdir(), out.mkdir()
    files = {"entry": os.urandom(10 << 10)}
    carried_in(tree, out, tmp_path / "gpu1", files)
    assert "1 entries" in merge_call(tree, tmp_path / "empty")
    assert carried(tree, tmp_path, "gpu2") == files


def test_a_merge_past_the_cap_drops_autotune_results_before_programs(tmp_path):
    tree, out = tmp_path / "tree", tmp_path / "out"
    tree.mkdir(), out.mkdir()
    # An old program and newer autotune results: the program stays, the results go.
    files = {
        "jit_chunk-old": os.urandom(700 << 10),
        "xla_gpu_per_fusion_autotune_cache_dir/a/fusion-1": os.urandom(400 << 10),
        "xla_gpu_per_fusion_autotune_cache_dir/a/fusion-2": os.urandom(400 << 10),
    }
    fill(tmp_path / "gpu1", files)
    os.utime(tmp_path / "gpu1" / "jit_chunk-old", (1e9, 1e9))
    cache_call("save_compile_cache", tree, tmp_path / "gpu1", out)
    assert "1 entries" in merge_call(tree, out, cap_mib=1)
    assert carried(tree, tmp_path, "gpu2") == {"jit_chunk-old": files["jit_chunk-old"]}


@pytest.mark.skipif(not shutil.which("git"), reason="needs git")
def test_the_room_for_a_cache_is_what_the_checkout_and_wheels_leave(tmp_path):
    tree = tmp_path / "tree"
    (tree / ".whl").mkdir(parents=True)
    subprocess.run(["git", "init", "-q", str(tree)], check=True)
    (tree / ".gitignore").write_text(".whl/\n.xla_cache/\n")
    (tree / "tracked").write_bytes(b"x" * 3000)
    (tree / ".whl" / "a.whl").write_bytes(b"w" * 5000)
    subprocess.run(["git", "-C", str(tree), "add", "tracked"], check=True)
    # 64 MiB travel with a call, 2 to spare: the tracked file, the unignored
    # .gitignore and the wheels take the rest.
    room = int(script_call("_carry_room", tree))
    assert room == 62 * 1024 * 1024 - 3000 - len(".whl/\n.xla_cache/\n") - 5000
