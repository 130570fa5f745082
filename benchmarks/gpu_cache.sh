# Sourced by the GPU scripts: JAX's persistent compilation cache carried between sessions.
# A lent machine starts bare, so every session's first call compiled its programs again
# (QMIX's halfcheetah chunk at 8 seeds x 32 envs: 43.7 s, 18.1 s from a cache, H100,
# 2026-12-15; MBVD's hopper chunk 184 s, H200, 2026-12-21).
# The cache travels as xz parts of at most 15 MiB in .xla_cache/ (git-ignored; carry it):
#   restore_compile_cache   unpacks .xla_cache/jax_cache.tar.xz.* into $JAX_CACHE, the
#                           folder the caller gives the runs (--set run.compile_cache=...)
#   save_compile_cache      packs that cache into $OUT/jax_cache.tar.xz.* (at most 2 parts;
#                           past 30 MiB only the entries this call compiled)
#   merge_compile_cache DIR here, after a call: the parts it brought back (in DIR) merged
#                           into .xla_cache/; where the pack passes what a call can carry
#                           beside the rest (the 64 MiB that travel, less the checkout's
#                           files, .whl and 2 MiB to spare; $CARRY_CACHE_MIB overrides)
#                           the autotune results go before the programs, the oldest first
# JAX keys an entry by the program, the jax version, the XLA flags and the device, so a
# stale entry is only never read; an H100 compiled its own entries for programs an H200's
# cache held (2026-12-24), so a call that packs only its own entries is merged, not copied,
# to keep both cards'.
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

# _keep_order DIR: DIR's files, the first to keep first: the compiled programs (files at
# the top), newest first, then what lies in folders (XLA's per-fusion autotune results,
# most of the files but useful only where a program is compiled again), newest first.
# Modification times survive tar; they are when an entry was written, not last read.
_keep_order() {
  (cd "$1" && find . -maxdepth 1 -type f -printf '%T@ %p\n' | sort -rn | cut -d' ' -f2- \
    && find . -mindepth 2 -type f -printf '%T@ %p\n' | sort -rn | cut -d' ' -f2-)
}

# _sum: the sum of the numbers on stdin, one a line (0 for none).
_sum() { awk '{s += $1} END {print s + 0}'; }

# _carry_room: the bytes a carried cache may take: 64 MiB travel with a call, and the
# checkout's tracked and unignored files and .whl travel too, with 2 MiB to spare.
_carry_room() {
  local used
  used=$( { git ls-files -z; git ls-files -oz --exclude-standard; } \
    | xargs -0 -r stat -c %s 2>/dev/null | _sum)
  [ -d .whl ] && used=$((used + $(find .whl -type f -printf '%s\n' | _sum)))
  echo $(((64 - 2) * 1024 * 1024 - used))
}

merge_compile_cache() {
  local from=${1:?usage: merge_compile_cache DIR} src tmp count size total need cap
  if [ -n "${CARRY_CACHE_MIB:-}" ]; then
    cap=$((CARRY_CACHE_MIB * 1024 * 1024))
  else
    cap=$(_carry_room)
  fi
  tmp=$(mktemp -d) || return 1
  mkdir -p "$tmp/cache"
  # The returned parts unpack last: an entry in both is the call's.
  for src in .xla_cache "$from"; do
    compgen -G "$src/jax_cache.tar.xz.*" >/dev/null || continue
    cat "$src"/jax_cache.tar.xz.* | tar -xJ -C "$tmp/cache" || { rm -rf "$tmp"; return 1; }
  done
  while :; do
    _keep_order "$tmp/cache" >"$tmp/list"
    count=$(wc -l <"$tmp/list")
    if [ "$count" -eq 0 ]; then
      echo "compile cache: no entries to merge"; rm -rf "$tmp"; return 0
    fi
    (cd "$tmp/cache" && XZ_OPT="-T0 -6" tar -cJ -T "$tmp/list" -f "$tmp/pack.tar.xz") \
      || { rm -rf "$tmp"; return 1; }
    size=$(stat -c %s "$tmp/pack.tar.xz")
    [ "$size" -le "$cap" ] && break
    # Too large: from the end of that order go entries of about the excess in unpacked
    # bytes, scaled by the pack's ratio (at least one entry); then pack again.
    total=$(cd "$tmp/cache" && xargs -d '\n' stat -c %s <"$tmp/list" | _sum)
    need=$(((size - cap) * total / size + 1))
    (cd "$tmp/cache" && tac "$tmp/list" | xargs -d '\n' stat -c '%s %n') \
      | awk -v need="$need" '{print substr($0, index($0, " ") + 1); got += $1; if (got >= need) exit}' \
      | (cd "$tmp/cache" && xargs -d '\n' rm -f)
  done
  mkdir -p .xla_cache && rm -f .xla_cache/jax_cache.tar.xz.*
  split -b 15M -d -a 1 "$tmp/pack.tar.xz" .xla_cache/jax_cache.tar.xz.
  echo "compile cache: $count entries, $size bytes packed in .xla_cache/ (room $cap)"
  rm -rf "$tmp"
}
