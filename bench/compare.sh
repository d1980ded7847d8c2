#!/usr/bin/env bash
# SB3 PPO (RL Zoo Pendulum-v1 hyperparameters) vs `polyc up --env pendulum`, seeds 0..4,
# or with ALGO=sac SB3 SAC vs `polyc up --env pendulum --algo sac`,
# one run at a time, on this machine. Writes a markdown table to /tmp/bench-compare.md
# (and prints it). Run it on a quiet machine: both sides are timed by the wall clock.
#
#   bench/compare.sh                     # seeds 0 1 2 3 4
#   SEEDS="0 1" bench/compare.sh         # fewer seeds
#   REPORT_ONLY=1 bench/compare.sh       # rebuild the table from $RESULTS without running
#   ALGO=sac bench/compare.sh            # SAC against SAC (SB3_NET_ARCH=64,64 for polyc's width)
#
# Environment: SEEDS, MAX_STEPS (300000), EVAL_EPISODES (100), SB3_VENV (/tmp/sb3-venv),
# SB3_THREADS (1; or auto), RUNS_DIR (/tmp/bench-runs), RESULTS (/tmp/bench-results),
# OUT (/tmp/bench-compare.md).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/.." && pwd)"
SEEDS="${SEEDS:-0 1 2 3 4}"
ALGO="${ALGO:-ppo}"
SB3_NET_ARCH="${SB3_NET_ARCH:-}"
MAX_STEPS="${MAX_STEPS:-300000}"
EVAL_EPISODES="${EVAL_EPISODES:-100}"
SB3_VENV="${SB3_VENV:-/tmp/sb3-venv}"
SB3_THREADS="${SB3_THREADS:-1}"
RUNS_DIR="${RUNS_DIR:-/tmp/bench-runs}"
RESULTS="${RESULTS:-/tmp/bench-results}"
OUT="${OUT:-/tmp/bench-compare.md}"
invocation="$(printf '%q ' "$0" "$@")"
invocation="ALGO=$ALGO SB3_NET_ARCH=$SB3_NET_ARCH SEEDS=\"$SEEDS\" MAX_STEPS=$MAX_STEPS EVAL_EPISODES=$EVAL_EPISODES SB3_THREADS=$SB3_THREADS ${invocation% }"
polyc="$root/target/release/polyc"

now() { date +%s.%N; }

if [[ -z "${REPORT_ONLY:-}" ]]; then
    mkdir -p "$RESULTS" "$RUNS_DIR"
    rm -f "$RESULTS"/commands.txt

    echo "== building polyc (release)" >&2
    (cd "$root" && cargo build --release -p polyc)
    echo "== SB3 venv" >&2
    SB3_VENV="$SB3_VENV" "$here/setup_venv.sh"

    {
        echo "date: $(date -u +%Y-%m-%dT%H:%M:%SZ)"
        echo "uname -a: $(uname -a)"
        echo "nproc: $(nproc)"
        echo "cpu: $(lscpu | sed -n 's/^Model name:[[:space:]]*//p' | head -1)"
        echo "memory: $(free -h | awk '/^Mem:/ {print $2}')"
        echo "loadavg before: $(cut -d' ' -f1-3 /proc/loadavg)"
        echo "polyc git: $(cd "$root" && git rev-parse --short HEAD 2>/dev/null || echo '?')$(cd "$root" && git diff --quiet 2>/dev/null || echo ' (dirty)')"
        echo "rustc: $(rustc --version)"
        echo "python: $("$SB3_VENV/bin/python" --version 2>&1)"
        echo "command: $invocation"
    } > "$RESULTS/machine.txt"

    for s in $SEEDS; do
        # SB3
        cmd=("$SB3_VENV/bin/python" "$here/sb3_pendulum.py" --seed "$s" --max-steps "$MAX_STEPS"
             --eval-episodes "$EVAL_EPISODES" --torch-threads "$SB3_THREADS" --out "$RESULTS/sb3-s$s.json"
             --algo "$ALGO" ${SB3_NET_ARCH:+--net-arch "$SB3_NET_ARCH"})
        echo "${cmd[*]}" >> "$RESULTS/commands.txt"
        echo "== seed $s: sb3  ($(cut -d' ' -f1 /proc/loadavg) load)" >&2
        "${cmd[@]}" 2> "$RESULTS/sb3-s$s.log" || { echo "sb3 seed $s failed, see $RESULTS/sb3-s$s.log" >&2; }
        tail -1 "$RESULTS/sb3-s$s.log" >&2

        # polyc
        run="bench-s$s"
        rm -rf "${RUNS_DIR:?}/$run"
        cmd=("$polyc" up --env pendulum --seed "$s" --no-progress --runs-dir "$RUNS_DIR" --run "$run"
             --max-env-steps "$MAX_STEPS" --eval-episodes "$EVAL_EPISODES")
        if [[ "$ALGO" == sac ]]; then cmd+=(--algo sac); fi
        echo "${cmd[*]}" >> "$RESULTS/commands.txt"
        echo "== seed $s: polyc ($(cut -d' ' -f1 /proc/loadavg) load)" >&2
        t0=$(now)
        "${cmd[@]}" > "$RESULTS/polyc-s$s.log" 2>&1 || { echo "polyc seed $s failed, see $RESULTS/polyc-s$s.log" >&2; }
        t1=$(now)
        # Whole process, including startup and waiting for the final certificate.
        awk -v a="$t0" -v b="$t1" 'BEGIN { printf "{\"process_wall_s\": %.3f}\n", b - a }' > "$RESULTS/polyc-s$s.process.json"
        if [[ -f "$RUNS_DIR/$run/summary.json" ]]; then
            cp "$RUNS_DIR/$run/summary.json" "$RESULTS/polyc-s$s.json"
        else
            rm -f "$RESULTS/polyc-s$s.json"
        fi
        grep -E "SOLVED|summary:" "$RESULTS/polyc-s$s.log" | head -2 >&2 || true
    done
    echo "loadavg after: $(cut -d' ' -f1-3 /proc/loadavg)" >> "$RESULTS/machine.txt"
fi

python3 "$here/compare_report.py" --results "$RESULTS" --seeds $SEEDS --algo "$ALGO" > "$OUT"
cat "$OUT"
echo "(written to $OUT; raw results in $RESULTS)" >&2
