"""Summarise finished recipe runs: returns per trial over seeds, a plot, timings.

    python benchmarks/plot_runs.py runs/pusher_bench/seed0 runs/pusher_bench/seed1 runs/pusher_bench/seed2 \
        --out runs/pusher_bench/returns.png --title "CADY on Pusher-v5" --window 11 15

Reads each run folder's ``metrics.json`` (written by ``recipes/cady_mbrl.py``), prints the return
of every trial per run with the median, the mean return over the trial window per run, and the
per-trial timings; plots median and min-max band; the last line is one JSON object
(``returns_median_by_trial``, ``window_mean``, ``trial_s``, ``plan_ms_median``, and with
``--target R``: ``first_reaching`` and ``min_after_first`` per run, the trial where a run first
reaches ``R`` and the lowest return from then on, null for a run that never reaches it, plus
``mean_return`` = median and IQM of the per-run mean return over trials 1.. with bootstrap
intervals, from ``seed_stats``).

Runs given as ``LABEL=FOLDER`` are grouped by label (e.g. ``CADY=runs/x/seed0 PETS=runs/y/seed0
...``): one table, window and ``--target`` summary per group, one colour per group in the plot
(median and min-max band each), and every JSON value above becomes ``{label: value}``.

``--smoke`` (CI), with no run folders: makes one tiny Cartpole recipe run of 2 trials
(``recipe_cartpole.SMOKE_OVERRIDES``) beside ``--out`` (default: a fresh temporary folder) and
summarises it over the window 1-2.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))
import utils_cady_mbrl as U  # noqa: E402
from seed_stats import first_reaching, min_after_first, summarize  # noqa: E402  (beside this script)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="*", type=Path)
    parser.add_argument("--out", type=Path, default=None, help="PNG path")
    parser.add_argument("--title", default="")
    parser.add_argument("--window", nargs=2, type=int, default=None, help="first and last trial to average")
    parser.add_argument("--target", type=float, default=None, help="e.g. 200: when each run first reaches it")
    parser.add_argument("--smoke", action="store_true", help="CI check: summarise a tiny recipe run made here")
    args = parser.parse_args()
    if args.smoke and not args.runs:
        args.out = args.out or Path(tempfile.mkdtemp(prefix="plot_runs_smoke_")) / "runs.png"
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from recipe_cartpole import SMOKE_CADY_OVERRIDES, SMOKE_OVERRIDES, run

        run(0, 2, [*SMOKE_OVERRIDES, *SMOKE_CADY_OVERRIDES], str(args.out.parent / "smoke_runs"))
        args.runs, args.window = [args.out.parent / "smoke_runs" / "seed0"], args.window or [1, 2]
    if not args.runs or args.out is None:
        parser.error("give run folders and --out (or --smoke)")
    groups: dict[str, list[Path]] = {}
    for run in args.runs:
        label, sep, folder = str(run).partition("=")
        groups.setdefault(label if sep else "", []).append(Path(folder) if sep else run)
    fig, ax = U.pyplot().subplots(figsize=(6, 3.6))
    colours = ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown"]
    summaries = {label: summarize_group(label, runs, args, ax, colours[k % len(colours)])
                 for k, (label, runs) in enumerate(groups.items())}
    ax.set_xlabel("trial (0 = random actions)")
    ax.set_ylabel("episode return")
    ax.set_title(args.title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")
    U.save_figure(fig, args.out)
    print(f"figure: {args.out}")
    if list(summaries) == [""]:
        print(json.dumps(summaries[""]))
    else:
        print(json.dumps({key: {label: s[key] for label, s in summaries.items()} for key in summaries[next(iter(summaries))]}))


def summarize_group(label: str, runs: list[Path], args, ax, colour: str) -> dict:
    """Print one group's tables, draw its curves on ``ax``; its JSON figures."""
    rows = {run: json.loads((run / "metrics.json").read_text()) for run in runs}
    trials = min(len(r) for r in rows.values())
    returns = {run: [r[t]["train/return"] for t in range(trials)] for run, r in rows.items()}
    median = [statistics.median(v[t] for v in returns.values()) for t in range(trials)]
    if label:
        print(f"\n{label}")
    print("trial " + " ".join(f"{run.name:>9}" for run in rows) + "    median")
    for t in range(trials):
        print(f"{t:>5} " + " ".join(f"{returns[run][t]:>9.1f}" for run in rows) + f" {median[t]:>9.1f}")
    window = None
    if args.window:
        lo, hi = args.window
        window = {run.name: statistics.mean(returns[run][lo : hi + 1]) for run in rows}
        print(f"mean return of trials {lo}-{hi}: {({k: round(v, 1) for k, v in window.items()})}, "
              f"median over runs {statistics.median(window.values()):.1f}")
    reach = {}
    if args.target is not None:
        reach = {"first_reaching": {run.name: first_reaching(returns[run], args.target) for run in rows},
                 "min_after_first": {run.name: min_after_first(returns[run], args.target) for run in rows},
                 "mean_return": summarize([statistics.mean(returns[run][1:]) for run in rows])}
        print(f"first trial at {args.target:g}: {reach['first_reaching']}; lowest return after it: "
              f"{reach['min_after_first']}; mean return over trials 1-{trials - 1}: median "
              f"{reach['mean_return']['median']:.1f} {reach['mean_return']['median_ci']}, IQM "
              f"{reach['mean_return']['iqm']:.1f} {reach['mean_return']['iqm_ci']} (95% bootstrap)")
    trial_s = {run.name: [round(x["time/trial_s"], 1) for x in r[:trials]] for run, r in rows.items()}
    plan_ms = {run.name: statistics.median(x["time/plan_ms_per_action"] for x in r[1:trials])
               for run, r in rows.items()}
    for run in rows:
        print(f"{run.name}: {sum(trial_s[run.name]):.0f} s over the trials, "
              f"median planning {plan_ms[run.name]:.0f} ms per action")
    xs = range(trials)
    for run in rows:
        ax.plot(xs, returns[run], color=colour, alpha=0.25, lw=1)
    ax.fill_between(xs, [min(v[t] for v in returns.values()) for t in xs],
                    [max(v[t] for v in returns.values()) for t in xs], color=colour, alpha=0.15,
                    label=f"{label}: min-max over runs" if label else "min-max over runs")
    ax.plot(xs, median, color=colour, marker="o",
            label=f"{label}: median of {len(rows)} runs" if label else f"median of {len(rows)} runs")
    return {"returns_median_by_trial": median, "window_mean": window, "trial_s": trial_s,
            "plan_ms_median": plan_ms, **reach}


if __name__ == "__main__":
    main()
