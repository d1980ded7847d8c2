#!/usr/bin/env bash
# The paper's four algorithms on Pendulum through the same pipeline — POLYC, PPO (β = 0),
# SAC, LAC — seeds 0..4, one run at a time, then for each final checkpoint:
#   - `polyc eval --episodes 100 --seed 1000000 --json` (Fig. 2: which episodes fall over);
#   - `polyc certify` of the run's Lyapunov critic V_θ, sound and heuristic (almost);
#   - for LAC also its own L(s, π(s)) (`--candidate lac`), sound and heuristic (Fig. 1);
#   - for seed 0 the pictures (landscape and phase portrait) of the sound certificate.
# Writes the tables to $OUT (and prints them); raw JSON in $RESULTS.
#
#   bench/algos.sh                          # all four, seeds 0..4
#   ALGOS="lac" SEEDS="0 1" bench/algos.sh  # fewer
#   REPORT_ONLY=1 bench/algos.sh            # rebuild the tables from $RESULTS
#
# Environment: ALGOS, SEEDS, MAX_STEPS (300000), CERT_TIMEOUT (300 s per certificate),
# RUNS_DIR (/tmp/algos-runs), RESULTS (/tmp/algos-results), OUT (/tmp/algos.md).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/.." && pwd)"
ALGOS="${ALGOS:-polyc ppo sac lac}"
SEEDS="${SEEDS:-0 1 2 3 4}"
MAX_STEPS="${MAX_STEPS:-300000}"
CERT_TIMEOUT="${CERT_TIMEOUT:-300}"
RUNS_DIR="${RUNS_DIR:-/tmp/algos-runs}"
RESULTS="${RESULTS:-/tmp/algos-results}"
OUT="${OUT:-/tmp/algos.md}"
polyc="$root/target/release/polyc"

# `certify NAME ARGS...`: one certificate as $RESULTS/NAME.json, its wall time beside
# it; a certificate that outlasts CERT_TIMEOUT is recorded as such, not dropped.
certify() {
    local name="$1"
    shift
    local t0 t1
    t0=$(date +%s.%N)
    if timeout "$CERT_TIMEOUT" "$polyc" certify "$@" > "$RESULTS/$name.json" 2> "$RESULTS/$name.log"; then
        t1=$(date +%s.%N)
        awk -v a="$t0" -v b="$t1" 'BEGIN { printf "{\"process_wall_s\": %.3f}\n", b - a }' > "$RESULTS/$name.time.json"
    else
        echo "{\"timed_out_or_failed\": true, \"timeout_s\": $CERT_TIMEOUT}" > "$RESULTS/$name.json"
    fi
}

if [[ -z "${REPORT_ONLY:-}" ]]; then
    mkdir -p "$RESULTS" "$RUNS_DIR"
    (cd "$root" && cargo build --release -p polyc)
    {
        echo "date: $(date -u +%Y-%m-%dT%H:%M:%SZ)"
        echo "nproc: $(nproc)"
        echo "cpu: $(lscpu | sed -n 's/^Model name:[[:space:]]*//p' | head -1)"
        echo "loadavg before: $(cut -d' ' -f1-3 /proc/loadavg)"
        echo "polyc git: $(cd "$root" && git rev-parse --short HEAD)$(cd "$root" && git diff --quiet || echo ' (dirty)')"
        echo "command: ALGOS=\"$ALGOS\" SEEDS=\"$SEEDS\" MAX_STEPS=$MAX_STEPS CERT_TIMEOUT=$CERT_TIMEOUT bench/algos.sh"
    } > "$RESULTS/machine.txt"
    for a in $ALGOS; do
        for s in $SEEDS; do
            run="$a-s$s"
            rm -rf "${RUNS_DIR:?}/$run"
            echo "== $run ($(cut -d' ' -f1 /proc/loadavg) load)" >&2
            "$polyc" up --env pendulum --algo "$a" --seed "$s" --no-progress --runs-dir "$RUNS_DIR" \
                --run "$run" --max-env-steps "$MAX_STEPS" > "$RESULTS/$run.up.log" 2>&1 \
                || echo "$run: polyc up failed, see $RESULTS/$run.up.log" >&2
            [[ -f "$RUNS_DIR/$run/summary.json" ]] || continue
            cp "$RUNS_DIR/$run/summary.json" "$RESULTS/$run.summary.json"
            ckpt=$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["checkpoint"])' "$RUNS_DIR/$run/summary.json")
            "$polyc" eval --checkpoint "$ckpt" --episodes 100 --seed 1000000 --json 2> /dev/null \
                | tail -1 > "$RESULTS/$run.eval.json"
            pics=()
            if [[ "$s" == 0 ]]; then pics=(--pictures "$RESULTS/pictures/$a"); mkdir -p "$RESULTS/pictures/$a"; fi
            certify "$run.critic.sound" --checkpoint "$ckpt" "${pics[@]}"
            certify "$run.critic.almost" --checkpoint "$ckpt" --cert-mode almost
            if [[ "$a" == lac ]]; then
                pics=()
                if [[ "$s" == 0 ]]; then pics=(--pictures "$RESULTS/pictures/lac-L"); mkdir -p "$RESULTS/pictures/lac-L"; fi
                certify "$run.lac.sound" --checkpoint "$ckpt" --candidate lac "${pics[@]}"
                certify "$run.lac.almost" --checkpoint "$ckpt" --candidate lac --cert-mode almost
            fi
            grep -E "SOLVED|summary:" "$RESULTS/$run.up.log" | head -2 >&2 || true
        done
    done
    echo "loadavg after: $(cut -d' ' -f1-3 /proc/loadavg)" >> "$RESULTS/machine.txt"
fi

python3 "$here/algos_report.py" --results "$RESULTS" --algos $ALGOS --seeds $SEEDS > "$OUT"
cat "$OUT"
echo "(written to $OUT; raw results in $RESULTS)" >&2
