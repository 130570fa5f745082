# Sourced by the GPU scripts: JAX's persistent compilation cache carried between sessions.
# A lent machine starts bare, so every session's first call compiled its programs again
# (MBVD's halfcheetah chunk 44 s, the hopper's 184 s on 2026-12-21/23; 18 s from a cache).
# The cache travels as xz parts of at most 15 MiB in .xla_cache/ (git-ignored; carry it):
#   restore_compile_cache   unpacks .xla_cache/jax_cache.tar.xz.* into the user cache
#   save_compile_cache      packs that cache into $OUT/jax_cache.tar.xz.* (at most 2 parts)
# Locally, replace .xla_cache/ with the parts a call brings back. Entries are keyed by the
# program, the jax version and the card, so H100 and H200 programs live side by side and a
# stale entry is only never read.
JAX_CACHE=${XDG_CACHE_HOME:-${HOME:-/root}/.cache}/mbvd_jax/jax_cache

restore_compile_cache() {
  compgen -G ".xla_cache/jax_cache.tar.xz.*" >/dev/null || return 0
  mkdir -p "$JAX_CACHE"
  cat .xla_cache/jax_cache.tar.xz.* | tar -xJ -C "$JAX_CACHE" \
    && echo "compile cache: $(find "$JAX_CACHE" -type f | wc -l) entries restored"
}

save_compile_cache() {
  [ -d "$JAX_CACHE" ] || return 0
  local tmp=/tmp/jax_cache.tar.xz
  XZ_OPT="-T0 -6" tar -cJ -C "$JAX_CACHE" . >"$tmp" || return 0
  local size; size=$(stat -c %s "$tmp")
  if [ "$size" -gt $((30 * 1024 * 1024)) ]; then
    echo "compile cache: $size bytes packed, over the 30 MiB that may come back; not saved"
    return 0
  fi
  split -b 15M -d -a 1 "$tmp" "$OUT/jax_cache.tar.xz."
  echo "compile cache: $(find "$JAX_CACHE" -type f | wc -l) entries, $size bytes packed"
}
