#!/usr/bin/env bash
# warp-lang for MJX's Warp backend, packed for the GPU machine (no network access): an xz
# tar of the wheel's contents split in two halves of 41 MB each, .warp/a and .warp/b, since
# a transfer to the GPU machine is limited to 64 MiB per command and a half has to fit
# beside the .whl wheels. Left out: examples, tests and warp-clang.so (Warp's CPU kernel
# compiler; the GPU path compiles with NVRTC). run_gpu.sh unpacks them into /tmp/site.
#   bash benchmarks/pack_warp.sh [VERSION]   (default: the version mujoco-mjx asks for)
set -euo pipefail
version=${1:-$(python3 -c "from importlib.metadata import requires as r
print(next(x.split('==')[1].split(';')[0].strip() for x in r('mujoco-mjx') if x.startswith('warp-lang')))")}
work=$(mktemp -d); trap 'rm -rf "$work"' EXIT
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 -d "$work" "warp-lang==$version"
(cd "$work" && python3 -m zipfile -e warp_lang-*.whl pkg && rm -rf pkg/warp/examples pkg/warp/tests pkg/warp/bin/warp-clang.so)
tar -C "$work/pkg" -cf - . | xz -6 -T0 > "$work/warp.tar.xz"
mkdir -p .warp && rm -f .warp/a .warp/b
half=$(( ($(stat -c %s "$work/warp.tar.xz") + 1) / 2 ))
head -c "$half" "$work/warp.tar.xz" > .warp/a
tail -c +"$((half + 1))" "$work/warp.tar.xz" > .warp/b
grep -qx "/.warp/" .git/info/exclude || echo "/.warp/" >> .git/info/exclude
ls -l .warp
