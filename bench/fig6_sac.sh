#!/usr/bin/env bash
# Fig. 6's SAC line: polyc's `--algo sac` on a MuJoCo environment, seeds one at a time,
# at a fixed budget, with the stop-set curve in each run's eval.jsonl.
#
#   bench/fig6_sac.sh hopper|walker2d [SEEDS...]      (default seeds 0 1 2 3 4)
#
# POLYC=path/to/polyc (built with --features mujoco; default target/release/polyc),
# RUNS=dir (default /tmp/fig6-sac), BUDGET=env steps (default 300000).
# SAC's nets are polyc's defaults (64 x 64, lr 1e-3): SB3's 256 x 256 is 7.4x slower
# (BENCHMARKS.md, "SAC on Hopper") and does not fit a session. The curve is the point,
# so the Lyapunov critic gets a single polish update and `polyc up` does not wait for
# a final certificate (SAC's critic is fitted only in the polish; its certificate
# here says nothing).
set -euo pipefail
env=${1:?usage: fig6_sac.sh hopper|walker2d [SEEDS...]}
shift
case $env in hopper | walker2d) ;; *) echo "fig6_sac.sh: unknown env '$env' (hopper or walker2d)" >&2; exit 2 ;; esac
seeds=("$@")
[ ${#seeds[@]} -gt 0 ] || seeds=(0 1 2 3 4)
polyc=${POLYC:-target/release/polyc}
runs=${RUNS:-/tmp/fig6-sac}
budget=${BUDGET:-300000}
mkdir -p "$runs"
for s in "${seeds[@]}"; do
  run="$env-sac-s$s"
  rm -rf "${runs:?}/$run"
  start=$(date +%s.%N)
  "$polyc" up --env "$env" --algo sac --seed "$s" --max-env-steps "$budget" --no-early-stop \
    --eval-every 8 --critic-polish-updates 1 --certify-timeout-s 0 --no-progress \
    --runs-dir "$runs" --run "$run" > "$runs/$run.log" 2>&1
  end=$(date +%s.%N)
  python3 - "$runs/$run/summary.json" "$start" "$end" <<'PY'
import json, sys
s = json.load(open(sys.argv[1]))
print(f"{s['run']}: held out {s['heldout_mean_return']:.1f} ± {s['heldout_std_return']:.1f}, "
      f"stop set {s['eval_mean_return']:.1f}, {s['env_steps']} env steps, "
      f"wall {s['wall_s']:.1f} s (process {float(sys.argv[3]) - float(sys.argv[2]):.1f} s)")
PY
done
