#!/usr/bin/env bash
# Builds the polyc container image FROM scratch, without any registry: the release
# binary, exactly the shared libraries `ldd` lists for it, and the dynamic loader.
# One image serves every role (router, learner, certifier, actor).
#
#   deploy/build-images.sh                 # cargo build --release, then the image
#   POLYC_BIN=target/release/polyc deploy/build-images.sh   # reuse a built binary
#
# Tags: ${POLYC_IMAGE:-polyc}:latest and ${POLYC_IMAGE:-polyc}:<git sha> (with a
# -dirty suffix when the work tree has uncommitted changes).
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
image="${POLYC_IMAGE:-polyc}"

if [ -n "${POLYC_BIN:-}" ]; then
  bin="$POLYC_BIN"
  [ -x "$bin" ] || { echo "build-images: POLYC_BIN=$bin is not an executable file" >&2; exit 1; }
else
  echo "== cargo build --release -p polyc"
  (cd "$repo" && cargo build --release --locked -p polyc)
  target="${CARGO_TARGET_DIR:-target}"
  case "$target" in /*) ;; *) target="$repo/$target" ;; esac
  bin="$target/release/polyc"
fi
command -v docker >/dev/null || { echo "build-images: docker is not installed" >&2; exit 1; }
command -v ldd >/dev/null || { echo "build-images: ldd is not installed (Debian: libc-bin)" >&2; exit 1; }

ctx="$(mktemp -d "${TMPDIR:-/tmp}/polyc-image.XXXXXX")"
trap 'rm -rf "$ctx"' EXIT
root="$ctx/rootfs"
mkdir -p "$root/bin" "$root/etc" "$root/tmp" "$root/runs"
chmod 1777 "$root/tmp"
# Debug line tables make the binary ~120 MB; the image does not need them (function
# names stay, so backtraces still name functions).
if command -v objcopy >/dev/null; then
  objcopy --strip-debug "$bin" "$root/bin/polyc"
else
  cp "$bin" "$root/bin/polyc"
fi

# `ldd` prints `name => /path (addr)` for libraries and `/path (addr)` for the loader;
# linux-vdso has no file. Copy each at its own path (symlinks resolved), so the
# loader finds them in its default directories without an ld.so.cache.
libs="$(ldd "$bin")"
if grep -q "not found" <<<"$libs"; then
  echo "build-images: $bin needs libraries this machine lacks:" >&2
  grep "not found" <<<"$libs" >&2
  exit 1
fi
if grep -q "not a dynamic executable" <<<"$libs"; then
  files=""
else
  files="$(awk '$2 == "=>" && $3 ~ /^\// { print $3 } $1 ~ /^\// { print $1 }' <<<"$libs" | sort -u)"
fi
for f in $files; do
  mkdir -p "$root$(dirname "$f")"
  cp -L "$f" "$root$f"
done
# glibc resolves names (tcp/router:7447) through NSS; its files and dns modules are
# built into libc.so.6 since glibc 2.34, and this says to use them.
printf 'hosts: files dns\n' >"$root/etc/nsswitch.conf"

sha="$(git -C "$repo" rev-parse --short=12 HEAD 2>/dev/null || true)"
if [ -n "$sha" ] && [ -n "$(git -C "$repo" status --porcelain --untracked-files=no 2>/dev/null)" ]; then
  sha="$sha-dirty"
fi
cp "$repo/deploy/Dockerfile" "$ctx/Dockerfile"
tags=(-t "$image:latest")
[ -n "$sha" ] && tags+=(-t "$image:$sha")
echo "== docker build ${tags[*]} (binary $bin; libraries: $(echo $files))"
# (The legacy builder, which needs no buildx plugin, warns that it is deprecated:
# show its output only when it fails.)
if ! out="$(docker build "${tags[@]}" --label "org.opencontainers.image.revision=${sha:-unknown}" "$ctx" 2>&1)"; then
  echo "$out" >&2
  echo "build-images: docker build failed" >&2
  exit 1
fi
docker image ls --format '{{.Repository}}:{{.Tag}} {{.ID}} {{.Size}}' "$image" | grep -E ":(latest|${sha:-latest})( |$)" || true
