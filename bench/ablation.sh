#!/usr/bin/env bash
# Critic-learning ablation on Pendulum: each ingredient of polyc's default Lyapunov risk
# switched off in turn, plus the paper's plain recipe and plain PPO, over seeds 0..4.
# Prints a markdown table (medians over seeds) of certified / empirical region of
# attraction (almost mode at the certifier's default ε = 0.1 % of the domain and again
# at a stricter ε = 0.02 %, and strict mode), Monte-Carlo success, eval return, env steps
# and wall time.
#
#   bench/ablation.sh                 # seeds 0 1 2 3 4
#   SEEDS="0 1" bench/ablation.sh
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/.." && pwd)"
SEEDS="${SEEDS:-0 1 2 3 4}"
RUNS_DIR="${RUNS_DIR:-/tmp/ablation-runs}"
polyc="${POLYC:-$root/target/release/polyc}"
[ -n "${POLYC:-}" ] || (cd "$root" && cargo build --release -p polyc >&2)
tmp="$(mktemp -d)"
mkdir -p "$RUNS_DIR"
echo '{"critic_mean_transitions": false}' > "$tmp/no-mean.json"

configs=(
  "defaults|"
  "no uniform starts (task's reset distribution only)|--uniform-starts 0"
  "uniform starts, full 200-step episodes|--uniform-start-steps 0"
  "no critic polish phase|--critic-polish-updates 0"
  "polish without learning-rate anneal|--critic-polish-anneal false"
  "training margin = certifier's a (risk_rate 0.1)|--risk-rate 0.1"
  "no risk margin a (risk_rate 0)|--risk-rate 0"
  "no positive-definiteness term|--risk-pd-weight 0"
  "critic on sampled transitions|--algo-config $tmp/no-mean.json"
  "paper's plain recipe (β 0.5, plain risk, sampled transitions, task starts, no polish)|--uniform-starts 0 --critic-polish-updates 0 --risk-rate 0 --risk-pd-weight 0 --algo-config $tmp/no-mean.json"
  "plain PPO (β 0), default critic|--beta 0"
)
rows=()
failed=()
for entry in "${configs[@]}"; do
  name="${entry%%|*}"; flags="${entry#*|}"
  for s in $SEEDS; do
    run="abl-$(echo "$name" | tr -c 'a-zA-Z0-9' '-' | cut -c1-40)-s$s"
    rm -rf "$RUNS_DIR/$run"
    # shellcheck disable=SC2086
    if ! "$polyc" up --env pendulum --seed "$s" --no-progress --runs-dir "$RUNS_DIR" --run "$run" $flags \
        > "$RUNS_DIR/$run.stdout" 2> "$RUNS_DIR/$run.stderr"; then
      failed+=("$name, seed $s: polyc up failed (see $RUNS_DIR/$run.stderr)")
      continue
    fi
    summary="$RUNS_DIR/$run/summary.json"
    if [ ! -f "$summary" ]; then
      failed+=("$name, seed $s: no $summary")
      continue
    fi
    # The same final checkpoint at a stricter ε: how much rests on the ε allowance.
    ckpt="$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["checkpoint"])' "$summary")"
    "$polyc" certify --checkpoint "$ckpt" --cert-mode almost --epsilon-fraction 0.0002 > "$RUNS_DIR/$run/cert-eps0.0002.json" 2> "$RUNS_DIR/$run/cert-eps0.0002.stderr" \
      || failed+=("$name, seed $s: polyc certify at ε 0.0002 failed (see $RUNS_DIR/$run/cert-eps0.0002.stderr)")
    rows+=("$name|$summary")
  done
done
python3 - "$SEEDS" "${rows[@]}" <<'PY'
import json, statistics, sys
seeds = sys.argv[1].split()
by = {}
for arg in sys.argv[2:]:
    name, path = arg.split("|", 1)
    s = json.load(open(path))
    s["_path"] = path
    by.setdefault(name, []).append(s)
def med(xs):
    xs = [x for x in xs if x is not None]
    return statistics.median(xs) if xs else float("nan")
print(f"Seeds {' '.join(seeds)}; medians over seeds. certified/empirical = certified volume fraction / empirical ROA fraction (0 when not validated).\n")
print("| configuration | validated (sound) | **sound** certified / empirical | heuristic almost | heuristic almost, ε 0.02 % | heuristic strict (validated) | Monte-Carlo success | eval return | solved | env steps | wall s |")
print("|---|---|---|---|---|---|---|---|---|---|---|")
import os
def tight(path):
    try:
        c = json.load(open(os.path.join(os.path.dirname(path), "cert-eps0.0002.json")))
    except (OSError, ValueError):
        return 0.0
    return c["certified_volume_fraction"] / c["empirical_roa_fraction"] if c["verdict"] == "validated" and c["empirical_roa_fraction"] else 0.0
for name, ss in by.items():
    ratio = [ (s["certified_volume_fraction"] or 0) / s["empirical_roa_fraction"] if s.get("empirical_roa_fraction") else 0 for s in ss]
    val = sum(1 for s in ss if s.get("verdict") == "validated")
    almost = [ (s.get("heuristic_almost_certified_volume_fraction") or 0) / s["empirical_roa_fraction"] if s.get("empirical_roa_fraction") else 0 for s in ss]
    strict = [ (s.get("heuristic_strict_certified_volume_fraction") or 0) / s["empirical_roa_fraction"] if s.get("empirical_roa_fraction") else 0 for s in ss]
    sval = sum(1 for s in ss if s.get("heuristic_strict_verdict") == "validated")
    mc = [s.get("mc_success_fraction") for s in ss if s.get("verdict") == "validated"]
    tt = [tight(s["_path"]) for s in ss]
    print(f"| {name} | {val}/{len(ss)} | {med(ratio):.4f} | {med(almost):.4f} | {med(tt):.4f} | {med(strict):.4f} ({sval}/{len(ss)}) | {med(mc) if mc else float('nan'):.3f} | {med([s['eval_mean_return'] for s in ss]):.1f} | {sum(s['solved'] for s in ss)}/{len(ss)} | {med([s['env_steps'] for s in ss]):.0f} | {med([s['wall_s'] for s in ss]):.1f} |")
PY
if [ "${#failed[@]}" -gt 0 ]; then
  echo "" >&2
  echo "${#failed[@]} run(s) failed and are not in the table:" >&2
  printf '  %s\n' "${failed[@]}" >&2
  exit 1
fi
if [ "${#rows[@]}" -eq 0 ]; then
  echo "no run produced a summary" >&2
  exit 1
fi
