#!/usr/bin/env python3
"""Markdown tables from bench/algos.sh's results: Fig. 2 (who solves, who falls over)
and Fig. 1 (what each algorithm's Lyapunov candidate certifies, sound and heuristic)."""

import argparse
import json
import statistics
from pathlib import Path

NAMES = {"polyc": "POLYC", "ppo": "PPO (β = 0)", "sac": "SAC", "lac": "LAC"}


def load(path):
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


def cert_cell(c):
    """`0.173` for a validated certificate, `not validated`, or why there is none."""
    if c is None:
        return "—"
    if c.get("timed_out_or_failed"):
        return f"no answer in {c['timeout_s']} s"
    if c.get("verdict") != "validated":
        return "not validated"
    return f"{c['certified_volume_fraction']:.3f}"


def median(xs):
    return statistics.median(xs) if xs else None


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--results", required=True)
    ap.add_argument("--algos", nargs="+", required=True)
    ap.add_argument("--seeds", nargs="+", required=True)
    a = ap.parse_args()
    r = Path(a.results)
    machine = (r / "machine.txt").read_text() if (r / "machine.txt").exists() else ""
    print("```")
    print(machine.strip())
    print("```")
    print()
    print("**Fig. 2** (evaluation: 100 deterministic episodes from `--seed 1000000`, the")
    print("environment's reset distribution; \"fell over\" = θ left (−π, π]):")
    print()
    print("| algorithm | solved (seeds) | env steps to solved, per seed | median | "
          "wall s to solved, median | eval mean return, per seed | fell over (of 100), per seed | "
          "median largest \\|θ\\| |")
    print("|---|---|---|---|---|---|---|---|")
    for algo in a.algos:
        steps, walls, rets, fells, maxes, solved = [], [], [], [], [], 0
        for s in a.seeds:
            run = f"{algo}-s{s}"
            sm = load(r / f"{run}.summary.json")
            ev = load(r / f"{run}.eval.json")
            if sm and sm.get("solved"):
                solved += 1
                steps.append(sm["solved_at_env_steps"])
                walls.append(sm["solved_at_wall_s"])
            else:
                steps.append(None)
            if ev:
                rep = ev["report"]
                rets.append(f"{rep['mean_return']:.1f}")
                fells.append(str(sum(rep["fell_over"])))
                maxes.extend(rep["max_abs_angle"])
            else:
                rets.append("—")
                fells.append("—")
        ok = [x for x in steps if x is not None]
        m = median(ok)
        w = median(walls)
        mx = median(maxes)
        print(
            f"| {NAMES.get(algo, algo)} | {solved}/{len(a.seeds)} | "
            + " / ".join(f"{x:,}".replace(",", " ") if x is not None else "not solved" for x in steps)
            + f" | {('%d' % m) if m is not None else '—'} | {('%.1f' % w) if w is not None else '—'} | "
            + " / ".join(rets)
            + " | "
            + " / ".join(fells)
            + f" | {('%.2f rad' % mx) if mx is not None else '—'} |"
        )
    print()
    print("**Fig. 1** (certified fraction of the domain D = [−π, π) × [−8, 8] per seed; **sound**")
    print("is a proof, **almost** is the paper's heuristic check and is not a region of attraction):")
    print()
    cols = []
    for algo in a.algos:
        cols.append((f"{NAMES.get(algo, algo)}: V_θ sound", f"{algo}-s{{s}}.critic.sound"))
        cols.append((f"{NAMES.get(algo, algo)}: V_θ almost (heuristic)", f"{algo}-s{{s}}.critic.almost"))
        if algo == "lac":
            cols.append(("LAC: its own L(s, π(s)) sound", "lac-s{s}.lac.sound"))
            cols.append(("LAC: its own L(s, π(s)) almost (heuristic)", "lac-s{s}.lac.almost"))
    print("| seed | " + " | ".join(c[0] for c in cols) + " |")
    print("|---|" + "---|" * len(cols))
    for s in a.seeds:
        cells = [cert_cell(load(r / (pat.format(s=s) + ".json"))) for _, pat in cols]
        print(f"| {s} | " + " | ".join(cells) + " |")
    print()
    print("Time to verify (sound, V_θ; seconds, per seed):")
    print()
    for algo in a.algos:
        ts = []
        for s in a.seeds:
            c = load(r / f"{algo}-s{s}.critic.sound.json")
            ts.append(f"{c['elapsed_s']:.1f}" if c and "elapsed_s" in c else "—")
        print(f"- {NAMES.get(algo, algo)}: " + " / ".join(ts))


if __name__ == "__main__":
    main()
