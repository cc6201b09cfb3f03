"""The Cartpole recipe with its default config over several seeds.

    python benchmarks/recipe_cartpole.py --seeds 3 --trials 10 [--jobs 2] [override ...]

Each seed is one full run of ``recipes/cady_mbrl.py`` (in-process, logger none unless
overridden, run folders under ``runs/bench_cartpole/``). Prints per-trial returns and timings
per seed and their medians; the last line is one JSON object with ``returns_median_by_trial``
(index 0 = the random trial 0), ``auroc_final`` and ``auroc_identifiable_final`` (one per seed),
``auroc_identifiable_trials`` (over every planner trial of every seed: ``mean``, ``at_1`` of
``of`` trials at 1.0; null for PETS) and
``wall_s_median``, ``min_after_first_200`` (per seed, the lowest return once that seed first
reached 200; null for a seed that never did) and ``falls_after_first_200`` (per seed, each shorter
episode after that as ``[trial, steps, where]``: ``"edge"`` when the cart ended within
:data:`EDGE_MARGIN` of the track's end, else ``"pole"``, read from the run's checkpoint buffer).
``--smoke`` (CI): 1 seed, 1 trial, the recipe shrunk by :data:`SMOKE_OVERRIDES` and
:data:`SMOKE_CADY_OVERRIDES` (not with ``model=pets``), run folders in a fresh temporary folder
unless ``--out`` is given.
"""
from __future__ import annotations

import json
import statistics
import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

RECIPES = Path(__file__).resolve().parents[1] / "recipes"
sys.path.insert(0, str(RECIPES))
import cady_mbrl  # noqa: E402
import run_folder as RF  # noqa: E402
import utils_cady_mbrl as U  # noqa: E402
from torchrl_cady.envs.cartpole import X_THRESHOLD  # noqa: E402
from seed_stats import first_reaching, min_after_first, seed_parser  # noqa: E402  (beside this script)

#: The recipe at tiny sizes, for the benchmarks' ``--smoke`` runs (any model; CADY's own below).
SMOKE_OVERRIDES = ["task.random_steps=40", "task.max_steps=20", "planner.horizon=4", "planner.iterations=2",
                   "planner.population=30", "fit.epochs=1"]
SMOKE_CADY_OVERRIDES = ["model.ig_samples=100", "model.ig_steps=4"]


#: A fall counts as "at the edge" when the cart ended within this many metres of the track's end
#: (|x| >= 2.4 - 0.5): the pole or the cart's bound gave way while braking there.
EDGE_MARGIN = 0.5


def run(seed: int, trials: int, overrides: list[str], out: str) -> dict:
    cfg = U.compose_recipe("cartpole", [f"seed={seed}", f"trials={trials}", "logger.backend=none", "progress=false",
                                        f"run_dir={out}/seed{seed}", *overrides])
    result = cady_mbrl.train(cfg)
    return {"seed": seed, "rows": result["rows"], "falls": falls_after_first(result["run_dir"], result["rows"])}


def falls_after_first(run_dir: str, rows: list[dict], target: float = 200.0) -> list[list]:
    """``[trial, steps, "edge" | "pole"]`` for each episode shorter than ``target`` after a run's
    first return of ``target``, from the transitions in its checkpoint (episodes in trial order)."""
    next_x = RF.load_checkpoint(f"{run_dir}/checkpoint.pt")["buffer"]["data"]["next"]["observation"][:, 0]
    return classify_falls(next_x.tolist(), rows, target)


def classify_falls(next_x: list[float], rows: list[dict], target: float = 200.0) -> list[list]:
    """:func:`falls_after_first` on the cart positions after every step of the run (trial 0's
    random steps first), as the recipe's rows count them.

        >>> rows = [{"trial": 0, "train/env_steps": 2}, *({"trial": t, "train/return": r, "train/episode_length": r}
        ...         for t, r in [(1, 3), (2, 200), (3, 2), (4, 1)])]
        >>> x = [0.0, 0.1, 0.0, 0.2, -1.5] + [0.0] * 200 + [1.0, 2.3, -0.7]
        >>> classify_falls(x, rows, target=200)
        [[3, 2, 'edge'], [4, 1, 'pole']]
    """
    falls, position, reached = [], int(rows[0]["train/env_steps"]), False
    for row in rows[1:]:
        steps = int(row["train/episode_length"])
        position += steps
        if reached and row["train/return"] < target:
            edge = abs(next_x[position - 1]) >= X_THRESHOLD - EDGE_MARGIN
            falls.append([row["trial"], steps, "edge" if edge else "pole"])
        reached = reached or row["train/return"] >= target
    return falls


def _rounded(values: list) -> list:
    return [None if v is None else round(v, 3) for v in values]  # None: PETS has no structure


def main() -> None:
    args = seed_parser(__doc__, out="runs/bench_cartpole").parse_args()
    if args.smoke:
        args.seeds, args.trials = 1, 1
        cady = "model=pets" not in args.overrides  # CADY's own keys do not exist in the PETS config
        args.overrides = [*SMOKE_OVERRIDES, *(SMOKE_CADY_OVERRIDES if cady else []), *args.overrides]
    args.out = args.out or (tempfile.mkdtemp(prefix="recipe_cartpole_smoke_") if args.smoke else "runs/bench_cartpole")
    with ProcessPoolExecutor(args.jobs) as pool:
        runs = list(pool.map(run, range(args.seeds), [args.trials] * args.seeds,
                             [args.overrides] * args.seeds, [args.out] * args.seeds))

    print(f"{'seed':>4} {'trial':>5} {'return':>7} {'AUROC':>6} {'fit s':>6} {'plan ms/act':>11} {'wall s':>7}")
    for r in runs:
        for row in r["rows"]:
            print(f"{r['seed']:>4} {row['trial']:>5} {row['train/return']:>7.1f} "
                  f"{row.get('causal/auroc', float('nan')):>6.3f} {row.get('time/fit_s', 0.0):>6.1f} "
                  f"{row['time/plan_ms_per_action']:>11.1f} {row['time/wall_s']:>7.1f}")
    by_trial = [statistics.median(r["rows"][t]["train/return"] for r in runs) for t in range(args.trials + 1)]
    auroc = [r["rows"][-1].get("causal/auroc") for r in runs]
    auroc_ident = [r["rows"][-1].get("causal/auroc_identifiable") for r in runs]
    wall = statistics.median(r["rows"][-1]["time/wall_s"] for r in runs)
    first_200 = first_reaching(by_trial, 200.0)
    # per seed: the lowest return once that seed first reached 200 (None: it never did)
    fallback = [min_after_first([row["train/return"] for row in r["rows"]], 200.0) for r in runs]
    print(f"median return by trial: {[round(v, 1) for v in by_trial]}; first median 200 at trial {first_200}; "
          f"lowest return after a seed's first 200: {fallback}")
    falls = [r["falls"] for r in runs]
    at_edge = sum(f[2] == "edge" for seed_falls in falls for f in seed_falls)
    print(f"falls after a seed's first 200 (trial, steps, where): {falls}; {at_edge} of "
          f"{sum(map(len, falls))} with the cart within {EDGE_MARGIN} m of the track's end")
    print(f"final AUROC per seed: {_rounded(auroc)} (6 identifiable edges: {_rounded(auroc_ident)}); "
          f"median wall time {wall:.0f} s per run")
    # every planner trial's structure, not only the last: one seed's final AUROC moves with rounding
    per_trial = [row["causal/auroc_identifiable"] for r in runs for row in r["rows"][1:] if "causal/auroc_identifiable" in row]
    trials_summary = ({"mean": statistics.mean(per_trial), "at_1": sum(v == 1.0 for v in per_trial), "of": len(per_trial)}
                      if per_trial else None)
    if trials_summary:
        print(f"identifiable-edge AUROC over every planner trial of every seed: mean {trials_summary['mean']:.3f}, "
              f"{trials_summary['at_1']} of {trials_summary['of']} at 1.0")
    print(json.dumps({"returns_median_by_trial": by_trial, "auroc_final": auroc,
                      "auroc_identifiable_final": auroc_ident, "auroc_identifiable_trials": trials_summary,
                      "wall_s_median": wall, "min_after_first_200": fallback, "falls_after_first_200": falls}))


if __name__ == "__main__":
    main()
