#!/usr/bin/env bash
# warp-lang for the device tool, in two carried pieces (its wheel, 149 MB, is over a call's
# 64 MiB): .wa/ (the first 50 MiB of warp.so's xz, so that .wa and the 9.8 MB tracked tree fit
# one call) and .wb/ (the rest of it, the rest of the package without the CPU backend,
# warp.so's SHA-256). Carry .wa in one call and .wb in the next on
# the same warm machine; experiments/gpu_session.sh's warp_install step joins them.
#   bash experiments/warp_pieces.sh      (from the repository root; needs pip, xz, split)
set -euo pipefail
for d in /.wa/ /.wb/; do grep -qx "$d" .git/info/exclude || echo "$d" >> .git/info/exclude; done
tmp=$(mktemp -d)
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 -d "$tmp" warp-lang==1.18.0
(cd "$tmp" && python3 -m zipfile -e warp_lang-*.whl x)
rm -rf .wa .wb && mkdir .wa .wb
xz -T2 -6 -c "$tmp/x/warp/bin/warp.so" | split -b 50M - "$tmp/wso."
mv "$tmp/wso.aa" .wa/ && mv "$tmp"/wso.a[b-z] .wb/
(cd "$tmp/x/warp/bin" && sha256sum warp.so) > .wb/warp.so.sha256
rm -rf "$tmp/x/warp/bin/warp.so" "$tmp/x/warp/bin/warp-clang.so" "$tmp/x/warp/examples" "$tmp/x/warp/tests"
tar -C "$tmp/x" -cJf .wb/warp_pkg.tar.xz warp warp_lang-1.18.0.dist-info
rm -rf "$tmp"
du -sb .wa .wb
