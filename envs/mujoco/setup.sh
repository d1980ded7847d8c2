#!/usr/bin/env bash
# Installs what the `mujoco` feature of polyc-envs builds and runs against, and prints the
# environment variables that point cargo at it.
#
#   eval "$(envs/mujoco/setup.sh)"
#   cargo nextest run --release -p polyc-envs --features mujoco
#
# Why PyPI's wheel: mujoco-rs 7.0.0 carries prebuilt bindings for MuJoCo 3.17.0 and links
# libmujoco.so at build time; the `mujoco==3.17.0` wheel ships exactly that library
# (libmujoco.so.3.17.0), and it is the same build gymnasium's environments step, so the
# golden tests compare one binary with itself. (Debian's libmujoco-dev is 2.2.2: too old.)
#
# What it does: a venv (MUJOCO_VENV, default /tmp/mujoco-venv) with mujoco 3.17.0 and
# gymnasium 1.4.0 (for envs/mujoco/record_golden.py; the Rust tests need only the
# library), and a link folder (MUJOCO_LINK_DIR, default $MUJOCO_VENV/link) holding
# `libmujoco.so` (what the linker looks for) and `libmujoco.so.3.17.0` (the SONAME the
# loader looks for), both symlinks to the wheel's library. The build scripts of
# polyc-envs and polyc put that folder into the rpath of what they link, so the binaries
# run without LD_LIBRARY_PATH; it is exported all the same, for anything linked otherwise.
#
# Progress goes to stderr; stdout is only the `export` lines, for eval.
set -euo pipefail

MUJOCO_VERSION=3.17.0
GYMNASIUM_VERSION=1.4.0
venv=${MUJOCO_VENV:-/tmp/mujoco-venv}
link_dir=${MUJOCO_LINK_DIR:-$venv/link}

if ! "$venv/bin/python" - "$MUJOCO_VERSION" "$GYMNASIUM_VERSION" >/dev/null 2>&1 <<'PY'
import sys, mujoco, gymnasium, imageio  # imageio: gymnasium's MuJoCo envs import it
assert (mujoco.__version__, gymnasium.__version__) == (sys.argv[1], sys.argv[2])
PY
then
  echo "== mujoco setup: installing mujoco==$MUJOCO_VERSION, gymnasium[mujoco]==$GYMNASIUM_VERSION into $venv" >&2
  [ -x "$venv/bin/python" ] || python3 -m venv "$venv" >&2
  "$venv/bin/pip" install -q "mujoco==$MUJOCO_VERSION" "gymnasium[mujoco]==$GYMNASIUM_VERSION" >&2
fi

lib=$("$venv/bin/python" -c 'import mujoco, os, sys; print(os.path.join(os.path.dirname(mujoco.__file__), "libmujoco.so." + sys.argv[1]))' "$MUJOCO_VERSION")
if [ ! -f "$lib" ]; then
  echo "mujoco setup: the mujoco wheel in $venv has no $lib" >&2
  exit 1
fi
mkdir -p "$link_dir"
ln -sfn "$lib" "$link_dir/libmujoco.so"
ln -sfn "$lib" "$link_dir/libmujoco.so.$MUJOCO_VERSION"
link_dir=$(cd "$link_dir" && pwd -P)  # mujoco-rs wants an absolute path
echo "== mujoco setup: $link_dir/libmujoco.so -> $lib" >&2

echo "export MUJOCO_DYNAMIC_LINK_DIR=$link_dir"
echo "export LD_LIBRARY_PATH=$link_dir${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
echo "export MUJOCO_PYTHON=$venv/bin/python"
