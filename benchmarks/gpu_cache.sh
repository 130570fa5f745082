# Sourced by the GPU scripts: JAX's persistent compilation cache carried between sessions.
# A lent machine starts bare, so every session's first call compiled its programs again
# (QMIX's halfcheetah chunk at 8 seeds x 32 envs: 43.7 s, 18.1 s from a cache, H100,
# 2026-12-15; MBVD's hopper chunk 184 s, H200, 2026-12-21).
# The cache travels as xz parts of at most 15 MiB in .xla_cache/ (git-ignored; carry it):
#   restore_compile_cache   unpacks .xla_cache/jax_cache.tar.xz.* into $JAX_CACHE, the
#                           folder the caller gives the runs (--set run.compile_cache=...)
#   save_compile_cache      packs that cache into $OUT/jax_cache.tar.xz.* (at most 2 parts;
#                           past 30 MiB only the entries this call compiled)
# Locally, replace .xla_cache/ with the parts a call brings back. JAX keys an entry by the
# program, the jax version, the XLA flags and the device topology, so a stale entry is only
# never read.
JAX_CACHE=${JAX_CACHE:-/tmp/mbvd_jax_cache}
RESTORED_AT=$JAX_CACHE.restored  # its time: when the carried entries were unpacked

restore_compile_cache() {
  compgen -G ".xla_cache/jax_cache.tar.xz.*" >/dev/null || return 0
  mkdir -p "$JAX_CACHE"
  cat .xla_cache/jax_cache.tar.xz.* | tar -xJ -C "$JAX_CACHE" \
    && echo "compile cache: $(find "$JAX_CACHE" -type f | wc -l) entries restored"
  # Unpacked entries keep their old times: what this call compiles is newer than this.
  touch "$RESTORED_AT"
}

# _pack_cache [find args...]: the cache's files that match, xz-packed beside it; their count.
# (JAX names its entries in letters, digits, '-' and '_', one per line of the list.)
_pack_cache() {
  (cd "$JAX_CACHE" && find . -type f "$@" >"$JAX_CACHE.list" \
    && XZ_OPT="-T0 -6" tar -cJ -T "$JAX_CACHE.list" -f "$JAX_CACHE.tar.xz" \
    && wc -l <"$JAX_CACHE.list")
}

save_compile_cache() {
  [ -d "$JAX_CACHE" ] || return 0
  # 30 MiB: two of the eight files a call brings back (JAX_CACHE_CAP_MIB for tests).
  local cap=$((${JAX_CACHE_CAP_MIB:-30} * 1024 * 1024)) count size
  count=$(_pack_cache) || return 0
  size=$(stat -c %s "$JAX_CACHE.tar.xz")
  # Too large with the restored entries: keep only what this call compiled.
  if [ "$size" -gt "$cap" ] && [ -f "$RESTORED_AT" ]; then
    count=$(_pack_cache -newer "$RESTORED_AT") || return 0
    size=$(stat -c %s "$JAX_CACHE.tar.xz")
  fi
  if [ "$size" -gt "$cap" ]; then
    echo "compile cache: $size bytes packed, over the $((cap / 1048576)) MiB that may" \
      "come back; not saved"
    return 0
  fi
  split -b 15M -d -a 1 "$JAX_CACHE.tar.xz" "$OUT/jax_cache.tar.xz."
  echo "compile cache: $count entries, $size bytes packed"
}
