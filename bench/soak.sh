#!/usr/bin/env bash
# A bounded soak: one router, one learner that never stops (--no-early-stop, no budget)
# and N actors over the router, all separate `polyc` processes on this machine, for a
# fixed time. Every SAMPLE_S seconds it records the resident memory (VmRSS) of the
# learner and the router and the learner's newest metrics line (env steps, updates, drop
# and lag counters). At the end it prints a markdown table and a verdict on growth: the
# last third's peak memory against the first third's, and the drop counters.
#
#   bench/soak.sh                            # ACTORS=32 DURATION_S=600 SAMPLE_S=30
#   ACTORS=8 DURATION_S=120 bench/soak.sh
#
# Each actor runs one environment (--n-envs 1) so 32 of them fit on a small machine;
# the learner's batch is set to 4096 (128 transitions per actor per version).
set -euo pipefail
ACTORS="${ACTORS:-32}"
DURATION_S="${DURATION_S:-600}"
SAMPLE_S="${SAMPLE_S:-30}"
# shellcheck source=bench/common.sh
. "$(dirname "${BASH_SOURCE[0]}")/common.sh"
rss_kib() { awk '/^VmRSS:/ {print $2}' "/proc/$1/status" 2>/dev/null || echo 0; }

rport="$(port)"
ep="tcp/127.0.0.1:$rport"
run=soak
"$polyc" router --listen "$ep" --rest-http-port none > "$work/router.log" 2>&1 &
router=$!
pids+=($router)
sleep 1
"$polyc" learner --run "$run" --runs-dir "$work" --connect "$ep" --no-early-stop \
  --max-env-steps 0 --checkpoint-every 50 --batch-size 4096 > "$work/learner.out" 2> "$work/learner.log" &
learner=$!
pids+=($learner)
sleep 3
for i in $(seq 1 "$ACTORS"); do
  "$polyc" actor --run "$run" --worker "a$i" --connect "$ep" --n-envs 1 > /dev/null 2> "$work/a$i.log" &
  pids+=($!)
done

machine
echo "command: ACTORS=$ACTORS DURATION_S=$DURATION_S SAMPLE_S=$SAMPLE_S bench/soak.sh ($(cd "$root" && git rev-parse --short HEAD))"
echo
samples="$work/samples.jsonl"
start=$(date +%s)
while :; do
  sleep "$SAMPLE_S"
  kill -0 "$learner" 2>/dev/null || { echo "the learner exited:" >&2; tail -20 "$work/learner.log" >&2; exit 1; }
  kill -0 "$router" 2>/dev/null || { echo "the router exited:" >&2; tail -20 "$work/router.log" >&2; exit 1; }
  t=$(( $(date +%s) - start ))
  line="$(tail -1 "$work/$run/metrics.jsonl" 2>/dev/null || echo '{}')"
  alive=0
  for p in "${pids[@]:2}"; do kill -0 "$p" 2>/dev/null && alive=$((alive + 1)); done
  printf '{"t": %d, "learner_kib": %d, "router_kib": %d, "actors_alive": %d, "m": %s}\n' \
    "$t" "$(rss_kib "$learner")" "$(rss_kib "$router")" "$alive" "$line" >> "$samples"
  [ "$t" -ge "$DURATION_S" ] && break
done

python3 - "$samples" <<'PY'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1])]
print("| t (s) | learner RSS (MiB) | router RSS (MiB) | actors alive | policy version | env steps | trained | stale batches | malformed | duplicate | workers seen |")
print("|---|---|---|---|---|---|---|---|---|---|---|")
for r in rows:
    m = r["m"]
    print(f"| {r['t']} | {r['learner_kib']/1024:.1f} | {r['router_kib']/1024:.1f} | {r['actors_alive']} | "
          f"{m.get('policy_version', '–')} | {m.get('env_steps', '–')} | {m.get('transitions_trained', '–')} | "
          f"{m.get('dropped_stale', '–')} | {m.get('dropped_malformed', '–')} | {m.get('dropped_duplicate', '–')} | "
          f"{len(m.get('workers_seen', []))} |")
k = max(1, len(rows) // 3)
for name in ("learner_kib", "router_kib"):
    first, last = max(r[name] for r in rows[:k]), max(r[name] for r in rows[-k:])
    print(f"\n{name.split('_')[0]}: peak RSS first third {first/1024:.1f} MiB, last third {last/1024:.1f} MiB ({last/first:.2f}×)")
m = rows[-1]["m"]
steps = m.get("env_steps", 0)
trained = m.get("transitions_trained", 0)
print(f"\nenv steps {steps}, trained {trained} ({100*trained/max(steps,1):.1f} %), stale batches {m.get('dropped_stale')}, "
      f"malformed {m.get('dropped_malformed')}, duplicate {m.get('dropped_duplicate')}, write errors {m.get('write_errors')}")
PY
