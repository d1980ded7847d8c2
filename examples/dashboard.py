#!/usr/bin/env python3
"""A live table of polyc runs, from their Zenoh topics (see docs/topics.md).

    python3 -m venv venv && venv/bin/pip install eclipse-zenoh==1.10.2
    venv/bin/python examples/dashboard.py                              # `polyc up` on this machine
    venv/bin/python examples/dashboard.py --connect tcp/ROUTER:7447 --run demo
    venv/bin/python examples/dashboard.py --zenoh-config OUT_DIR/dashboard/zenoh.json5 --connect tls/ROUTER:7447

One row per learner update (policy version, env steps, mean return, actors seen), one per
evaluation, one per phase of the run (training, polishing, certifying, done: from
`polyc/<run>/status`; the `done` row carries the summary's held-out return and final
verdict) and one per certificate (checkpoint version, verdict, soundness, certified volume, empirical
region of attraction). The soundness says what the verdict is worth: `sound` is a proof
over the whole continuum (the certified volume is that of proven boxes), `heuristic` a
check at cell centres or samples (the "volume" is a count of centres). The certifier
publishes a quick heuristic certificate of a checkpoint, then the sound one of the same
version. All payloads read here are JSON with encoding application/json.
"""

import argparse
import json
import queue
import sys
import time

import zenoh

COLUMNS = "{:<8}  {:<26}  {:<11}  {:>7}  {:>10}  {:>11}  {:>6}  {:<13}  {:<9}  {:>9}  {:>8}"
HEADER = COLUMNS.format(
    "time", "run", "event", "version", "env steps", "mean return", "actors",
    "verdict", "soundness", "certified", "emp. ROA",
)


def pct(x):
    return "-" if x is None else f"{100 * x:.2f}%"


def num(x, fmt="{:.1f}"):
    return "-" if x is None else fmt.format(x)


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--connect",
                   help="Zenoh endpoint of polyc up or a router (default tcp/127.0.0.1:7447, "
                        "or the endpoints of --zenoh-config)")
    p.add_argument("--zenoh-config", metavar="FILE",
                   help="a Zenoh JSON5 config to start from: TLS, user/password, e.g. the "
                        "secure profile's dashboard identity (deploy/secure/make-certs.sh "
                        "writes OUT_DIR/dashboard/zenoh.json5)")
    p.add_argument("--run", default="*", help="run id, or * for every run (default)")
    p.add_argument("--until-certificate", action="store_true",
                   help="exit 0 once a certificate has been shown")
    p.add_argument("--until-sound", action="store_true",
                   help="exit 0 once a sound certificate (validated or not) has been shown")
    p.add_argument("--until-done", action="store_true",
                   help="exit 0 once the run's status says done (its summary shown)")
    p.add_argument("--timeout", type=float, metavar="S",
                   help="give up after S seconds (exit 1 with a message)")
    p.add_argument("--every", type=float, default=1.0, metavar="S",
                   help="at most one learner row and one eval row per run every S seconds (default 1)")
    args = p.parse_args()

    if args.zenoh_config:
        try:
            conf = zenoh.Config.from_file(args.zenoh_config)
        except zenoh.ZError as e:
            sys.exit(f"dashboard: cannot read Zenoh config {args.zenoh_config}: {e}")
    else:
        conf = zenoh.Config()
        args.connect = args.connect or "tcp/127.0.0.1:7447"
    conf.insert_json5("mode", '"client"')
    if args.connect:
        conf.insert_json5("connect/endpoints", json.dumps([args.connect]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    where = args.connect or conf.get_json("connect/endpoints")
    deadline = None if args.timeout is None else time.monotonic() + args.timeout
    # Started before `polyc up` (or the router): wait for the endpoint, saying so.
    said = False
    while True:
        try:
            session = zenoh.open(conf)
            break
        except zenoh.ZError as e:
            if deadline is not None and time.monotonic() >= deadline:
                sys.exit(f"dashboard: cannot connect to {where} within {args.timeout:g} s: {e}")
            if not said:
                print(f"dashboard: waiting for {where} (is polyc up or a router running?)",
                      file=sys.stderr, flush=True)
                said = True
            time.sleep(1.0)

    # Subscriber callbacks run on Zenoh's threads: hand samples to the main thread.
    samples = queue.Queue()
    prefix = f"polyc/{args.run}"
    subs = [session.declare_subscriber(f"{prefix}/{topic}/**", samples.put)
            for topic in ("metrics", "certificates")]
    subs.append(session.declare_subscriber(f"{prefix}/status", samples.put))
    # Published before we subscribed: the certifier answers `get` with its latest
    # certificate, the learner with the run's status.
    for what in ("certificates/**", "status"):
        for reply in session.get(f"{prefix}/{what}"):
            if reply.ok is not None:
                samples.put(reply.ok)

    actors = {}        # run -> set of worker ids
    last_row = {}      # run, or (run, "eval") -> time of its last learner / eval row
    held_eval = {}     # run -> the newest eval row not printed (rate limit), shown at a phase change
    phases = {}        # run -> the last phase shown
    print(f"dashboard: watching {prefix}/{{metrics,certificates,status}} via {where}", flush=True)
    print(HEADER, flush=True)
    try:
        while True:
            wait = None if deadline is None else deadline - time.monotonic()
            if wait is not None and wait <= 0:
                what = ("the run's end" if args.until_done else
                        "a sound certificate" if args.until_sound else
                        "a certificate" if args.until_certificate else "the end of --timeout")
                sys.exit(f"dashboard: timed out after {args.timeout:g} s waiting for {what}")
            try:
                sample = samples.get(timeout=wait)
            except queue.Empty:
                continue
            key = str(sample.key_expr).split("/")   # polyc/<run>/<topic>/...
            try:
                msg = json.loads(sample.payload.to_bytes())
            except ValueError:
                print(f"dashboard: {'/'.join(key)} is not JSON, skipped", file=sys.stderr)
                continue
            run, topic, now = key[1], key[2], time.strftime("%H:%M:%S")
            if topic == "metrics" and key[3] == "actor":
                actors.setdefault(run, set()).add(msg["worker"])
            elif topic == "metrics" and key[3] == "learner":
                if time.monotonic() - last_row.get(run, -1e9) < args.every:
                    continue
                last_row[run] = time.monotonic()
                print(COLUMNS.format(
                    now, run, "learner", msg["policy_version"], msg["env_steps"],
                    num(msg["mean_return"]), len(actors.get(run, ())), "", "", "", ""), flush=True)
            elif topic == "metrics" and key[3] == "eval":
                row = COLUMNS.format(
                    now, run, "eval", msg["policy_version"], msg["env_steps"],
                    num(msg["mean_return"]), "", "", "", "", "")
                if time.monotonic() - last_row.get((run, "eval"), -1e9) < args.every:
                    held_eval[run] = row
                    continue
                last_row[(run, "eval")] = time.monotonic()
                held_eval.pop(run, None)
                print(row, flush=True)
            elif topic == "status":
                phase = msg.get("phase")
                if phases.get(run) == phase:
                    continue
                phases[run] = phase
                if run in held_eval:          # the last evaluation before the change
                    print(held_eval.pop(run), flush=True)
                summary = msg.get("summary") or {}
                print(COLUMNS.format(
                    now, run, phase, msg["policy_version"], msg["env_steps"],
                    num(summary.get("heldout_mean_return", msg.get("eval_mean_return"))), "",
                    summary.get("verdict") or "", summary.get("soundness") or "",
                    pct(summary.get("certified_volume_fraction")),
                    pct(summary.get("empirical_roa_fraction"))), flush=True)
                if phase == "done" and args.until_done:
                    return
            elif topic == "certificates":
                # Schema 2 certificates carry no soundness: they were all heuristic.
                soundness = msg.get("soundness", "heuristic")
                print(COLUMNS.format(
                    now, run, "certificate", msg["checkpoint_version"], "", "", "",
                    msg["verdict"], soundness,
                    pct(msg["certified_volume_fraction"]),
                    pct(msg["empirical_roa_fraction"])), flush=True)
                if args.until_certificate or (args.until_sound and soundness == "sound"):
                    return
    except KeyboardInterrupt:
        pass
    finally:
        for s in subs:
            s.undeclare()
        session.close()


if __name__ == "__main__":
    main()
