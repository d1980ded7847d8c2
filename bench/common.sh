# Sourced by the benchmark scripts that start `polyc` processes on this machine:
# `$root`, the `$polyc` binary (POLYC overrides it), a scratch `$work` directory, the
# `pids` every started process is added to (all killed, and `$work` removed, on exit),
# `port` (a free loopback port) and `machine` (the line every table starts with).
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
polyc="${POLYC:-$root/target/release/polyc}"
[ -x "$polyc" ] || { echo "build first: cargo build --release" >&2; exit 1; }
work="$(mktemp -d)"
pids=()
# Waits for the processes it stops: a learner writes its final checkpoint on SIGTERM,
# and removing `$work` under it fails.
cleanup() {
  for p in "${pids[@]:-}"; do kill "$p" 2>/dev/null || true; done
  for p in "${pids[@]:-}"; do wait "$p" 2>/dev/null || true; done
  rm -rf "$work"
}
trap cleanup EXIT
port() { python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])'; }
machine() {
  echo "machine: $(nproc) cores, $(lscpu | sed -n 's/^Model name:[[:space:]]*//p' | head -1); load before $(cut -d' ' -f1-3 /proc/loadavg)"
}
