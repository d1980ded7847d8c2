#!/usr/bin/env bash
# Env steps/s of a distributed run against the number of actors (each with the default
# segment, 2 envs × the env's steps), as separate `polyc` processes on this machine:
# peer to peer (actors connect to the learner), over a router, and over a router with
# the actors in network namespaces of their own (`netns`: two "hosts", each joined to
# the router's namespace by a veth pair, actors alternating between them; needs root and
# iproute2). The figure is the learner's: env steps received between its first and last
# update over the wall time between them (metrics.jsonl), so start-up is not counted.
# Beside it, the learner's own shares of that time: its updates, and the stop-set
# evaluation it runs after each update (eval.jsonl's eval_s): where collection stops
# being the limit. No certifier: this measures collection and training only. Prints a
# markdown table.
#
#   bench/actors.sh                    # ENV=pendulum ACTORS="1 2 4" STEPS=150000
#   ACTORS="1 2" STEPS=60000 bench/actors.sh
#   ENV=hopper ACTORS="1 2 4 8" TOPOLOGIES="p2p router netns" STEPS=100000 \
#     POLYC=target/release/polyc bench/actors.sh   # a polyc built with --features mujoco
#   LEARNER_ARGS="--eval-episodes 1" ENV=hopper bench/actors.sh   # extra learner flags
set -euo pipefail
ACTORS="${ACTORS:-1 2 4}"
STEPS="${STEPS:-150000}"
ENV="${ENV:-pendulum}"
TOPOLOGIES="${TOPOLOGIES:-p2p router}"
read -r -a learner_args <<< "${LEARNER_ARGS:-}"
# shellcheck source=bench/common.sh
. "$(dirname "${BASH_SOURCE[0]}")/common.sh"

# Two network namespaces, "hosts" 10.77.1.2 and 10.77.2.2, each a veth pair away from
# this namespace (10.77.k.1), removed on exit.
netns=()
make_hosts() {
  local k ns
  for k in 1 2; do
    ns="polyc-bench-$$-h$k"
    ip netns add "$ns"
    netns+=("$ns")
    ip link add "pcb$$h$k" type veth peer name eth0 netns "$ns"
    ip addr add "10.77.$k.1/24" dev "pcb$$h$k"
    ip link set "pcb$$h$k" up
    ip -n "$ns" addr add "10.77.$k.2/24" dev eth0
    ip -n "$ns" link set eth0 up
    ip -n "$ns" link set lo up
  done
}
drop_hosts() {
  local ns
  for ns in "${netns[@]:-}"; do [ -n "$ns" ] && ip netns del "$ns" 2>/dev/null || true; done
}
trap 'cleanup; drop_hosts' EXIT

measure() { # topology n_actors
  local topo="$1" n="$2" run="bench-$ENV-$1-$2" lport rport ep
  lport="$(port)"
  local learner_net=(--listen "tcp/127.0.0.1:$lport")
  ep="tcp/127.0.0.1:$lport"
  if [ "$topo" != p2p ]; then
    rport="$(port)"
    local listen="tcp/127.0.0.1:$rport"
    [ "$topo" = netns ] && listen="tcp/0.0.0.0:$rport"
    "$polyc" router --listen "$listen" --rest-http-port none > "$work/$run-router.log" 2>&1 &
    pids+=($!)
    ep="tcp/127.0.0.1:$rport"
    learner_net=(--connect "$ep")
    sleep 1
  fi
  "$polyc" learner --run "$run" --env "$ENV" --runs-dir "$work" "${learner_net[@]}" \
    --no-early-stop --max-env-steps "$STEPS" --critic-polish-updates 0 --certify-timeout-s 0 \
    "${learner_args[@]}" > "$work/$run-learner.out" 2> "$work/$run-learner.log" &
  local lpid=$!
  pids+=($lpid)
  sleep 1
  for i in $(seq 1 "$n"); do
    if [ "$topo" = netns ]; then
      local k=$(( (i - 1) % 2 + 1 ))
      ip netns exec "${netns[$((k - 1))]}" "$polyc" actor --run "$run" --env "$ENV" --worker "a$i" \
        --connect "tcp/10.77.$k.1:$rport" > /dev/null 2> "$work/$run-a$i.log" &
    else
      "$polyc" actor --run "$run" --env "$ENV" --worker "a$i" --connect "$ep" > /dev/null 2> "$work/$run-a$i.log" &
    fi
    pids+=($!)
  done
  wait "$lpid" || { echo "learner failed ($topo, $n actors):" >&2; tail -5 "$work/$run-learner.log" >&2; return 1; }
  python3 - "$work/$run/metrics.jsonl" "$topo" "$n" "$work/$run/eval.jsonl" <<'PY'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1])]
a, b = rows[0], rows[-1]
wall = max(b["wall_s"] - a["wall_s"], 1e-9)
rate = (b["env_steps"] - a["env_steps"]) / wall
updating = sum(r["update_s"] for r in rows[1:]) / wall
# The evaluations between the same updates (eval.jsonl: one per update, after it).
evals = [json.loads(l) for l in open(sys.argv[4])][: len(rows) - 1]
evaluating = sum(e.get("eval_s", 0.0) for e in evals) / wall
print(f"| {sys.argv[2]} | {sys.argv[3]} | {len(rows)} | {b['env_steps']} | {rate:,.0f} | {100 * updating:.0f} % | {100 * evaluating:.0f} % | {b['dropped_stale']} |")
PY
  for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done
  pids=()
  sleep 1
}

case " $TOPOLOGIES " in *" netns "*) make_hosts ;; esac
machine
echo "command: ${LEARNER_ARGS:+LEARNER_ARGS=\"$LEARNER_ARGS\" }ENV=$ENV ACTORS=\"$ACTORS\" TOPOLOGIES=\"$TOPOLOGIES\" STEPS=$STEPS bench/actors.sh"
echo
echo "| topology | actors | updates | env steps | env steps/s (learner, first→last update) | learner updating | learner evaluating | stale batches dropped |"
echo "|---|---|---|---|---|---|---|---|"
for topo in $TOPOLOGIES; do
  for n in $ACTORS; do
    measure "$topo" "$n"
  done
done
