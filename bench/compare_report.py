#!/usr/bin/env python3
"""Markdown table from bench/compare.sh's results directory (standard library only).

Reads <results>/sb3-s<N>.json (bench/sb3_pendulum.py), <results>/polyc-s<N>.json (a copy
of polyc's runs/<run>/summary.json), <results>/polyc-s<N>.process.json and
<results>/machine.txt, <results>/commands.txt.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics


def load(path: str):
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


def fmt(v, spec=".1f"):
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return format(v, spec)
    return str(v)


def med(xs):
    xs = [x for x in xs if x is not None]
    return statistics.median(xs) if xs else None


def ratio(a, b):
    return a / b if a is not None and b not in (None, 0) else None


def table(header, rows):
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(fmt(c) if not isinstance(c, str) else c for c in r) + " |" for r in rows]
    return "\n".join(out)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--results", default="/tmp/bench-results")
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    p.add_argument("--algo", choices=["ppo", "sac"], default="ppo",
                   help="which pair the results are: SB3 PPO vs polyc, or SB3 SAC vs polyc --algo sac")
    a = p.parse_args()
    R = a.results

    sb3 = {s: load(os.path.join(R, f"sb3-s{s}.json")) for s in a.seeds}
    pc = {s: load(os.path.join(R, f"polyc-s{s}.json")) for s in a.seeds}
    pp = {s: load(os.path.join(R, f"polyc-s{s}.process.json")) or {} for s in a.seeds}

    def g(d, k):
        return None if d is None else d.get(k)

    def pc_steps(d):
        # Env steps at the first solved evaluation; the whole run's steps if never solved.
        if d is None:
            return None
        return d.get("solved_at_env_steps") if d.get("solved_at_env_steps") is not None else d.get("env_steps")

    A = a.algo.upper()
    lines = [f"# SB3 {A} vs polyc{' --algo ' + a.algo if a.algo != 'ppo' else ''} on Pendulum-v1", ""]
    for name in ("machine.txt", "commands.txt"):
        path = os.path.join(R, name)
        if os.path.exists(path):
            with open(path) as f:
                body = f.read().rstrip()
            lines += [f"## {name.split('.')[0]}", "", "```", body, "```", ""]

    # SB3
    rows = []
    for s in a.seeds:
        d = sb3[s]
        rows.append([s, g(d, "solved"), g(d, "env_steps"), g(d, "train_wall_s"), g(d, "eval_wall_s"),
                     g(d, "total_wall_s"), g(d, "eval_mean_return"), g(d, "heldout_mean_return"),
                     g(d, "heldout_solved"), g(d, "torch_threads")])
    ok = [d for d in sb3.values() if d]
    rows.append(["**median**", f"{sum(bool(d['solved']) for d in ok)}/{len(a.seeds)}",
                 med([g(d, "env_steps") for d in ok]), med([g(d, "train_wall_s") for d in ok]),
                 med([g(d, "eval_wall_s") for d in ok]), med([g(d, "total_wall_s") for d in ok]),
                 med([g(d, "eval_mean_return") for d in ok]), med([g(d, "heldout_mean_return") for d in ok]),
                 f"{sum(bool(d.get('heldout_solved')) for d in ok)}/{len(a.seeds)}", ""])
    v = next((d["versions"] for d in ok), {})
    lines += [f"## SB3 {A} (RL Zoo Pendulum-v1 hyperparameters)", "",
              "versions: " + ", ".join(f"{k} {x}" for k, x in v.items()), "",
              table(["seed", "solved", "env steps", "train s (no eval)", "eval s", "total s (train+eval)",
                     "eval return (stop set)", "held-out return", "held-out solved", "torch threads"], rows), ""]

    # polyc
    rows = []
    for s in a.seeds:
        d = pc[s]
        cvf = g(d, "certified_volume_fraction")
        rows.append([s, g(d, "solved"), g(d, "solved_at_env_steps"), g(d, "env_steps"),
                     g(d, "solved_at_wall_s"), g(d, "wall_s"), pp[s].get("process_wall_s"),
                     g(d, "eval_mean_return"), g(d, "heldout_mean_return"), g(d, "heldout_solved"),
                     g(d, "verdict") or "–",
                     None if cvf is None else 100 * cvf])
    ok = [d for d in pc.values() if d]
    cvfs = [100 * d["certified_volume_fraction"] for d in ok if d.get("certified_volume_fraction") is not None]
    rows.append(["**median**", f"{sum(bool(d['solved']) for d in ok)}/{len(a.seeds)}",
                 med([g(d, "solved_at_env_steps") for d in ok]), med([g(d, "env_steps") for d in ok]),
                 med([g(d, "solved_at_wall_s") for d in ok]), med([g(d, "wall_s") for d in ok]),
                 med([pp[s].get("process_wall_s") for s in a.seeds]),
                 med([g(d, "eval_mean_return") for d in ok]), med([g(d, "heldout_mean_return") for d in ok]),
                 f"{sum(bool(d.get('heldout_solved')) for d in ok)}/{len(a.seeds)}", "", med(cvfs)])
    lines += ["## polyc up --env pendulum", "",
              table(["seed", "solved", "solved at env steps", "env steps", "solved at wall s", "wall_s",
                     "process s", "eval return (stop set)", "held-out return", "held-out solved", "verdict",
                     "sound certified vol %"], rows), ""]

    # Ratios of medians.
    sb_steps = med([g(d, "env_steps") for d in sb3.values() if d])
    sb_train = med([g(d, "train_wall_s") for d in sb3.values() if d])
    sb_total = med([g(d, "total_wall_s") for d in sb3.values() if d])
    pc_wall = med([g(d, "wall_s") for d in pc.values() if d])
    pc_solved_wall = med([g(d, "solved_at_wall_s") for d in pc.values() if d])
    pc_proc = med([pp[s].get("process_wall_s") for s in a.seeds])
    pc_st = med([pc_steps(d) for d in pc.values() if d])
    rows = [
        ["wall: SB3 train (no eval) / polyc wall_s", sb_train, pc_wall, ratio(sb_train, pc_wall)],
        ["wall: SB3 total (train+eval) / polyc wall_s", sb_total, pc_wall, ratio(sb_total, pc_wall)],
        ["wall: SB3 total / polyc solved_at_wall_s", sb_total, pc_solved_wall, ratio(sb_total, pc_solved_wall)],
        ["wall: SB3 total / polyc whole process", sb_total, pc_proc, ratio(sb_total, pc_proc)],
        ["env steps: SB3 / polyc (at solve)", sb_steps, pc_st, ratio(sb_steps, pc_st)],
    ]
    lines += ["## Ratios of medians (SB3 / polyc; > 1 means polyc is faster or needs fewer steps)", "",
              table(["ratio", "SB3 median", "polyc median", "SB3 / polyc"],
                    [[r[0], fmt(r[1]), fmt(r[2]), fmt(r[3], ".2f")] for r in rows]), ""]

    lines += [
        "## How to read this", "",
        "- Medians are over all seeds, solved or not (an unsolved run counts with the time and "
        "steps it used up to the budget); the `solved` median column gives the count solved.",
        "- Both sides call an update solved when the deterministic policy's mean return over "
        "100 episodes (a fixed set of initial states from the reset distribution) is >= -200, "
        + ("evaluated after every update (SB3: 4096 env steps; polyc: its batch, 1024 by "
           "default), and stop there: polyc evaluates four times as often, which favours it "
           "on the stop set (see the held-out columns)." if a.algo == "ppo" else
           "evaluated every 256 env steps (SB3) / after every publication of 256 transitions "
           "(polyc), and stop there."),
        "- The stop set decides when to stop, so its figure favours the luckiest update. Both sides "
        "also run the final policy on 100 held-out episodes (other seeds from the same reset "
        "distribution, never used for the stop decision): `held-out return` and `held-out solved`.",
        "- SB3 `train s` excludes the evaluations; `total s` includes them (about 0.3-0.5 s per "
        "evaluation in Python). Model construction and imports are in neither.",
        "- polyc `wall_s` is reported as polyc writes it: from the start of training to the "
        "learner's stop, so it includes polyc's in-process evaluation after each update (cheap, "
        "in Rust) and shares the cores with the certifier certifying intermediate checkpoints "
        "(every 5 updates) concurrently; it does not include waiting for the final checkpoint's "
        "certificate. `process s` is the whole `polyc up` process measured from outside "
        "(startup, training, final certification, summary).",
        "- SB3 uses torch with the thread count in its column (1 by default: 2 threads was slower "
        "on this 2-core machine).",
    ]
    print("\n".join(lines))


if __name__ == "__main__":
    main()
