#!/usr/bin/env bash
# Create (if missing) the venv for the SB3 baseline and install bench/requirements.txt.
#   bench/setup_venv.sh            # venv at /tmp/sb3-venv
#   SB3_VENV=/some/dir bench/setup_venv.sh
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
venv="${SB3_VENV:-/tmp/sb3-venv}"
py="${PYTHON:-python3}"
t0=$(date +%s)
if [[ ! -x "$venv/bin/python" ]]; then
    echo "setup_venv: creating $venv with $($py --version 2>&1)" >&2
    "$py" -m venv "$venv"
    "$venv/bin/python" -m pip install -q --upgrade pip
fi
# A no-op when everything is already installed at the pinned versions.
"$venv/bin/python" -m pip install -q --disable-pip-version-check -r "$here/requirements.txt"
"$venv/bin/python" - <<'PY'
import gymnasium, numpy, stable_baselines3, torch
print(f"setup_venv: torch {torch.__version__} (cuda available: {torch.cuda.is_available()}), "
      f"stable-baselines3 {stable_baselines3.__version__}, gymnasium {gymnasium.__version__}, "
      f"numpy {numpy.__version__}")
PY
echo "setup_venv: $venv is $(du -sh "$venv" | cut -f1) on disk" \
     "(torch $(du -sh "$venv"/lib/python3*/site-packages/torch | cut -f1)," \
     "nvidia $(du -shc "$venv"/lib/python3*/site-packages/nvidia* 2>/dev/null | tail -1 | cut -f1))," \
     "setup took $(( $(date +%s) - t0 )) s" >&2
