#!/usr/bin/env python3
"""Learning curves, the paper's Fig. 6: return against env steps, several seeds per
algorithm, from polyc run directories and SB3 curve CSVs, drawn to a PNG, with a table of
the final returns on stdout.

  bench/curves.py --out docs/img/fig6-hopper.png --title "Hopper-v5" \\
      --polyc "POLYC=runs/hopper-polyc-s*" --polyc "PPO=runs/hopper-ppo-s*" \\
      --csv "SB3 PPO=bench/results/sb3-hopper-ppo-s*.csv" [--budget 1000000] [--source eval|train]

Needs Python 3.11 and matplotlib (numpy comes with it), e.g. in the SB3 venv:
  python3 -m venv /tmp/sb3-venv && /tmp/sb3-venv/bin/pip install matplotlib
  /tmp/sb3-venv/bin/python bench/curves.py ...

Each match of a LABEL=GLOB is one seed of that label, and the legend and the table keep
the labels in the order given:

- `--polyc LABEL=GLOB`: run directories. By default a seed's curve is its `eval.jsonl`,
  the learner's deterministic evaluation after every update (`mean_return`, on the same
  stop-set episodes every time: the figure that decides "solved"). `--source train`
  takes `metrics.jsonl`'s `mean_return` instead, the mean return of the last 100
  training episodes the actors reported; lines where it is null (no episode had ended)
  are skipped, and with `--uniform-starts 1`, the default on the certification tasks,
  every line is null: there only the evaluation is a curve.
  - The polish phase is left out (`--keep-polish` keeps it): once the policy is final
    the learner goes on updating the critic alone, with actors still stepping, and each
    evaluation repeats the frozen policy's, under a new version and more env steps. A
    flat tail of env steps spent on no policy change would read as learning that
    stalled, and would not be comparable with SB3's curves, which stop at the budget.
    It is found as the last lines that repeat the line before them exactly (mean and
    std: a policy that changed does not evaluate to the same two floats); with
    `--source train` the training lines after that version are dropped too.
  - A resumed run can step back: a learner killed after updates it had not checkpointed
    is resumed from the checkpoint, and logs again from its env steps. Where a line's
    env steps are not above the previous line's, the earlier lines at or past them are
    dropped (that life's progress was lost), and stderr says how many.
- `--csv LABEL=GLOB`: CSV files with the columns env_steps,mean_return (others are
  ignored), env_steps strictly rising: `bench/sb3_mujoco.py --curve` writes them.

A label's seeds are put on one grid of `--points` env-step values, from the latest first
point to the earliest last point among its seeds (and not past `--budget`), by linear
interpolation between each seed's own points, so every point of the line and of the band
is over all the seeds, and nothing is extrapolated: where a seed has data outside that
range it is not drawn, and stderr says so. The line is the mean over seeds, the band
their min..max. `--budget N` also ends the x axis at N.

The table (markdown) gives, per label, the seeds and the final return: each seed's value
at the grid's last point, mean ± std over the seeds (population std; 0 for one seed), and
that point's env steps.

Errors name what is wrong and exit with status 2: a glob that matches nothing, a match
that is not a run directory (polyc) or not a file (CSV), a file missing, without the
columns, or without a single point, a grid that is empty because the seeds' env-step
ranges do not overlap.
"""

from __future__ import annotations

import argparse
import csv
import glob
import json
import math
import os
import sys
from dataclasses import dataclass

try:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.ticker import EngFormatter
except ImportError as e:  # pragma: no cover - depends on the interpreter
    sys.exit(
        f"bench/curves.py needs matplotlib ({e}): "
        "python3 -m venv /tmp/sb3-venv && /tmp/sb3-venv/bin/pip install matplotlib"
    )


class InputError(Exception):
    """Bad input, named: exit status 2."""


@dataclass
class Seed:
    name: str  # the run directory or CSV file
    x: list[float]
    y: list[float]


@dataclass
class Series:
    label: str
    kind: str  # "polyc" or "csv"
    pattern: str
    seeds: list[Seed]


def note(msg: str) -> None:
    print(f"curves: {msg}", file=sys.stderr)


def read_jsonl(path: str) -> list[tuple[int, dict]]:
    """(line number, record) of every line. A half-written last line (a learner killed
    mid-write; the next learner cuts it) is skipped with a note; any other line that is
    not a JSON object is an error."""
    try:
        with open(path, encoding="utf-8") as f:
            text = f.read()
    except OSError as e:
        raise InputError(f"{path}: {e.strerror}") from e
    lines = text.split("\n")
    out = []
    for i, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError as e:
            if i == len(lines):  # no newline after it: torn
                note(f"{path}: skipping the half-written last line {i}")
                continue
            raise InputError(f"{path}: line {i} is not JSON: {e}") from e
        if not isinstance(rec, dict):
            raise InputError(f"{path}: line {i} is not a JSON object")
        out.append((i, rec))
    return out


def field(path: str, i: int, rec: dict, key: str, nullable: bool = False):
    if key not in rec:
        raise InputError(f"{path}: line {i} has no {key!r} field (keys: {', '.join(rec)})")
    v = rec[key]
    if v is None and nullable:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise InputError(f"{path}: line {i}: {key!r} is {v!r}, not a number")
    return v


def drop_stepped_back(name: str, pts: list[tuple[float, float, int]]) -> list:
    """A resumed run's lines, the superseded ones of the life before dropped."""
    kept: list = []
    dropped = 0
    for p in pts:
        while kept and kept[-1][0] >= p[0]:
            kept.pop()
            dropped += 1
        kept.append(p)
    if dropped:
        note(f"{name}: dropped {dropped} line(s) of a life a resume went back past")
    return kept


def frozen_from(evals: list[tuple[float, float, int, float]]) -> int:
    """Index of the last training evaluation: the first of the trailing lines that
    repeat their predecessor's (mean, std) exactly (the polish phase)."""
    k = len(evals) - 1
    while k > 0 and evals[k - 1][1] == evals[k][1] and evals[k - 1][3] == evals[k][3]:
        k -= 1
    return k


def polyc_seed(run_dir: str, source: str, keep_polish: bool) -> Seed:
    if not os.path.isdir(run_dir):
        raise InputError(f"{run_dir} is not a run directory")
    eval_path = os.path.join(run_dir, "eval.jsonl")
    evals = None
    if source == "eval" and not os.path.isfile(eval_path):
        raise InputError(
            f"{eval_path} does not exist (older learners published the evaluation on "
            "Zenoh only; --source train reads metrics.jsonl)"
        )
    if os.path.isfile(eval_path):
        # With --source train only for where the polish phase starts.
        evals = []
        for i, rec in read_jsonl(eval_path):
            steps = field(eval_path, i, rec, "env_steps")
            mean = field(eval_path, i, rec, "mean_return", nullable=True)
            std = field(eval_path, i, rec, "std_return", nullable=True)
            version = field(eval_path, i, rec, "policy_version")
            if mean is None:  # a NaN return is written as null
                note(f"{eval_path}: line {i} has no mean_return (NaN); skipped")
                continue
            evals.append((steps, mean, version, std))
        evals = drop_stepped_back(eval_path, evals)
        if not evals and source == "eval":
            raise InputError(f"{eval_path}: no evaluation in it")
    last_training_version = None
    if evals and not keep_polish:
        k = frozen_from(evals)
        if k < len(evals) - 1:
            last_training_version = evals[k][2]
            evals = evals[: k + 1]
    if source == "eval":
        return Seed(run_dir, [e[0] for e in evals], [e[1] for e in evals])

    path = os.path.join(run_dir, "metrics.jsonl")
    if not os.path.isfile(path):
        raise InputError(f"{path} does not exist")
    if not evals and not keep_polish:
        note(f"{run_dir}: no evaluations in eval.jsonl to tell the polish phase by; its lines are kept")
    pts = []
    nulls = 0
    for i, rec in read_jsonl(path):
        steps = field(path, i, rec, "env_steps")
        mean = field(path, i, rec, "mean_return", nullable=True)
        version = field(path, i, rec, "policy_version")
        if mean is None:
            nulls += 1
            continue
        pts.append((steps, mean, version))
    pts = drop_stepped_back(path, pts)
    if last_training_version is not None:
        pts = [p for p in pts if p[2] <= last_training_version]
    if not pts:
        raise InputError(
            f"{path}: no line with a training mean_return ({nulls} null: no training episode "
            "ended, as with --uniform-starts 1; --source eval draws the evaluation)"
        )
    return Seed(run_dir, [p[0] for p in pts], [p[1] for p in pts])


def csv_seed(path: str) -> Seed:
    if not os.path.isfile(path):
        raise InputError(f"{path} is not a file")
    try:
        with open(path, newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f)
            columns = reader.fieldnames or []
            rows = list(reader)
    except (OSError, csv.Error, UnicodeDecodeError) as e:
        raise InputError(f"{path}: {e}") from e
    missing = [c for c in ("env_steps", "mean_return") if c not in columns]
    if missing:
        raise InputError(
            f"{path}: no column {' or '.join(missing)} (columns: {', '.join(columns) or 'none'}; "
            "expected env_steps,mean_return as bench/sb3_mujoco.py --curve writes)"
        )
    if not rows:
        raise InputError(f"{path}: no rows")
    x, y = [], []
    for n, row in enumerate(rows, 2):  # line 1 is the header
        try:
            steps, ret = float(row["env_steps"]), float(row["mean_return"])
        except (TypeError, ValueError) as e:
            raise InputError(f"{path}: line {n}: {e}") from e
        if not (math.isfinite(steps) and math.isfinite(ret)):
            raise InputError(f"{path}: line {n}: not finite: {row}")
        if x and steps <= x[-1]:
            raise InputError(f"{path}: line {n}: env_steps {steps:g} does not rise (after {x[-1]:g})")
        x.append(steps)
        y.append(ret)
    return Seed(path, x, y)


def parse_series(kind: str, spec: str) -> tuple[str, str, str]:
    label, eq, pattern = spec.partition("=")
    if not eq or not label.strip() or not pattern.strip():
        raise argparse.ArgumentTypeError(f"{spec!r} is not LABEL=GLOB")
    return kind, label.strip(), pattern.strip()


def load(kind: str, label: str, pattern: str, source: str, keep_polish: bool) -> Series:
    matches = sorted(glob.glob(os.path.expanduser(pattern)))
    if not matches:
        raise InputError(f"--{kind} {label}={pattern}: the glob matches nothing")
    if kind == "polyc":
        seeds = [polyc_seed(m, source, keep_polish) for m in matches]
    else:
        seeds = [csv_seed(m) for m in matches]
    return Series(label, kind, pattern, seeds)


def on_grid(s: Series, budget: float | None, points: int):
    """(grid, values[seed, point]): the seeds interpolated where all of them have data."""
    lo = max(seed.x[0] for seed in s.seeds)
    hi = min(seed.x[-1] for seed in s.seeds)
    if budget is not None:
        hi = min(hi, budget)
    if hi < lo:
        spans = ", ".join(f"{seed.name}: {seed.x[0]:g}..{seed.x[-1]:g}" for seed in s.seeds)
        raise InputError(
            f"{s.label}: no env steps where every seed has data"
            + (f" up to --budget {budget:g}" if budget is not None else "")
            + f" ({spans})"
        )
    for seed in s.seeds:
        if seed.x[0] < lo or seed.x[-1] > hi:
            note(
                f"{s.label}: {seed.name} has points over {seed.x[0]:g}..{seed.x[-1]:g}; "
                f"drawn over {lo:g}..{hi:g}, where every seed has data"
                + (" (and within --budget)" if budget is not None and seed.x[-1] > budget else "")
            )
    grid = np.linspace(lo, hi, points) if hi > lo else np.array([lo])
    values = np.array([np.interp(grid, seed.x, seed.y) for seed in s.seeds])
    return grid, values


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        epilog="\n\n".join(__doc__.split("\n\n")[1:]),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", required=True, metavar="PNG", help="picture to write")
    p.add_argument("--title", default="", help="the picture's title, e.g. Hopper-v5")
    p.add_argument(
        "--polyc",
        dest="series",
        action="append",
        default=[],
        metavar="LABEL=GLOB",
        type=lambda s: parse_series("polyc", s),
        help="polyc run directories, one per seed",
    )
    p.add_argument(
        "--csv",
        dest="series",
        action="append",
        metavar="LABEL=GLOB",
        type=lambda s: parse_series("csv", s),
        help="env_steps,mean_return CSV files, one per seed",
    )
    p.add_argument("--budget", type=float, metavar="ENV_STEPS", help="end every curve and the x axis here")
    p.add_argument("--source", choices=["eval", "train"], default="eval", help="polyc runs: eval.jsonl or metrics.jsonl")
    p.add_argument("--keep-polish", action="store_true", help="polyc runs: draw the polish phase too")
    p.add_argument("--points", type=int, default=200, help="grid points per label")
    a = p.parse_args(argv)
    if not a.series:
        p.error("nothing to draw: give at least one --polyc or --csv LABEL=GLOB")
    if a.points < 2:
        p.error("--points must be at least 2")
    if a.budget is not None and a.budget <= 0:
        p.error("--budget must be positive")
    labels = [label for _, label, _ in a.series]
    dupes = sorted({label for label in labels if labels.count(label) > 1})
    if dupes:
        p.error(f"label(s) given twice: {', '.join(dupes)} (the legend could not tell them apart)")
    out_dir = os.path.dirname(os.path.abspath(a.out))
    if not os.path.isdir(out_dir):
        p.error(f"--out {a.out}: directory {out_dir} does not exist")

    try:
        series = [load(kind, label, pat, a.source, a.keep_polish) for kind, label, pat in a.series]
        curves = [(s, *on_grid(s, a.budget, a.points)) for s in series]
    except InputError as e:
        print(f"curves: {e}", file=sys.stderr)
        return 2

    fig, ax = plt.subplots(figsize=(7.5, 4.6), dpi=150)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (s, grid, values) in enumerate(curves):
        c = colors[i % len(colors)]
        n = len(s.seeds)
        ax.plot(grid, values.mean(axis=0), color=c, lw=1.8, label=f"{s.label} ({n} seed{'s' if n != 1 else ''})")
        if n > 1:
            ax.fill_between(grid, values.min(axis=0), values.max(axis=0), color=c, alpha=0.2, lw=0)
    ax.set_xlabel("env steps")
    if a.source == "eval":
        ax.set_ylabel("return (deterministic evaluation)")
    else:
        ax.set_ylabel("return (polyc: training episodes)")
    ax.xaxis.set_major_formatter(EngFormatter(sep=""))
    left = min(grid[0] for _, grid, _ in curves)
    right = a.budget if a.budget is not None else 1.02 * max(grid[-1] for _, grid, _ in curves)
    ax.set_xlim(min(0.0, left), right)
    if a.title:
        ax.set_title(a.title)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", frameon=False)
    ax.text(
        0.99,
        0.01,
        "line: mean over seeds; band: min..max",
        transform=ax.transAxes,
        ha="right",
        va="bottom",
        fontsize=7,
        color="0.4",
    )
    fig.tight_layout()
    fig.savefig(a.out)
    note(f"wrote {a.out}")

    print("| label | seeds | final return (mean ± std over seeds) | at env steps |")
    print("|---|---|---|---|")
    for s, grid, values in curves:
        final = values[:, -1]
        print(f"| {s.label} | {len(s.seeds)} | {final.mean():.1f} ± {final.std():.1f} | {grid[-1]:.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
