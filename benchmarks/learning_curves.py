"""CADY vs PETS learning curves on Cartpole: same seeds, same trials, one figure.

    python benchmarks/learning_curves.py [--seeds 3] [--trials 10] [--jobs 1] [override ...]

Every (model, seed) is one run of ``recipes/cady_mbrl.py`` through ``recipe_cartpole.run`` with
``resume=true``, in its own folder ``<out>/<model>/seed<k>``: rerunning the script continues each
unfinished run from its last trial and only reloads the finished ones. Changing a setting needs a
new ``--out``, or the runs continue with the trials already made under the old one.

PETS is the recipe's ``model=pets`` (mbrl-lib's 5 x 3 x 200 ensemble and training defaults), but
its planner is **reduced** so that the whole default setting fits in an hour on 2 CPU cores:
CEM population ``--pets-population`` (200) and ``--pets-particles`` (5, one per member under
TSinf) instead of mbrl-lib's 500 and 20. CADY plans with the recipe's defaults (population 500,
1 particle). Both use horizon 15 and 5 iterations. A GPU is used when torch sees one.

Writes the figure (mean over seeds with a min-max band, individual seeds faint, the PETS
tutorial's returns dashed) and a CSV (model, seed, trial, return, plan_ms, wall_s). Prints a
table of return by trial and one of planning cost: in-run wall ms per action (shared machine,
so contended) and the CPU ms of one planner call timed in isolation, PETS at mbrl-lib's full
setting included. The last line is one JSON object (``cady_returns_mean_by_trial``,
``pets_returns_mean_by_trial``, their ``_min_by_trial``, ``first_mean_200``, ``cady_plan_ms``,
``pets_plan_ms``, ``plan_cpu_ms_isolated``, the settings, wall times, ``seeds``, ``trials``, ...).

``--smoke`` (CI): 1 seed, 1 trial of the recipe shrunk by ``recipe_cartpole.SMOKE_OVERRIDES``, PETS
planning with population 30; runs, figure and CSV in a fresh temporary folder unless ``--out``
(and ``--figure``, ``--csv``) are given, so the committed figure and CSV are never touched.
"""
from __future__ import annotations

import json
import math
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from recipe_cartpole import SMOKE_CADY_OVERRIDES, SMOKE_OVERRIDES, run  # noqa: E402  (puts recipes/ on the path)
import utils_cady_mbrl as U  # noqa: E402
from seed_stats import seed_parser  # noqa: E402

MODELS = ("cady", "pets")
#: mbrl-lib's PETS tutorial on cartpole (REFERENCE section 4): returns of planner trials 1..10.
PETS_TUTORIAL = [41, 55, 116, 186, 200, 200, 200, 200, 200, 200]
PETS_FULL = {"population": 500, "particles": 20}  # mbrl-lib's tutorial planner


def model_overrides(model: str, pets: dict, cady: list[str] = ()) -> list[str]:
    if model == "cady":
        return list(cady)
    return ["model=pets", *(f"planner.{k}={v}" for k, v in pets.items())]


def run_model(model: str, seed: int, trials: int, overrides: list[str], out: str) -> dict:
    # The recipe resumes from <out>/<model>/seed<k>/checkpoint.pt, or starts the run afresh.
    result = run(seed, trials, ["resume=true", *overrides], f"{out}/{model}")
    return {"model": model, **result}


def planner_ms(overrides: list[str], calls: int = 3) -> float:
    """Milliseconds of one warm-started planner call from a reset state, timed alone.

    CPU: process time of this one-thread process, so other jobs on the machine do not count.
    The model is freshly built: planning cost does not depend on the weights.
    """
    cfg = U.compose_recipe("cartpole", ["progress=false", *overrides])
    torch.set_num_threads(cfg.threads)
    task = U.resolve_task(cfg)
    _, model = U.make_world_models(cfg, task)
    env = task.make_env(device=cfg.device, seed=0)
    planner = U.make_planner(cfg, model, task, env.action_spec)
    obs = env.reset()["observation"]
    env.close()
    cuda = torch.device(cfg.device).type == "cuda"
    clock = time.perf_counter if cuda else time.process_time
    _, plan = planner.plan(obs)  # warm-up
    if cuda:
        torch.cuda.synchronize()
    start = clock()
    for _ in range(calls):
        _, plan = planner.plan(obs, plan)
    if cuda:
        torch.cuda.synchronize()
    return 1e3 * (clock() - start) / calls


def summarise(runs: list[dict], trials: int) -> dict:
    """Per model: returns [seed, trial], their mean/min/max/std over seeds, and plan ms per action
    over every planner step of every seed (total planning time / total steps)."""
    out = {}
    for model in MODELS:
        rows = [r["rows"] for r in runs if r["model"] == model]
        returns = np.array([[row["train/return"] for row in rs[: trials + 1]] for rs in rows])
        planned = [row for rs in rows for row in rs[1 : trials + 1]]
        steps = sum(row["train/episode_length"] for row in planned)
        plan_ms = sum(row["time/plan_ms_per_action"] * row["train/episode_length"] for row in planned) / steps
        out[model] = {"returns": returns, "mean": returns.mean(0), "min": returns.min(0), "max": returns.max(0),
                      "std": returns.std(0), "plan_ms": plan_ms, "steps": int(steps),
                      "wall_s": [rs[-1]["time/wall_s"] for rs in rows]}
    return out


def write_csv(runs: list[dict], path: Path) -> None:
    rows = [{"model": r["model"], "seed": r["seed"], "trial": row["trial"], "return": f"{row['train/return']:.2f}",
             "plan_ms": "" if math.isnan(ms := row["time/plan_ms_per_action"]) else f"{ms:.2f}",
             "wall_s": f"{row['time/wall_s']:.2f}"} for r in runs for row in r["rows"]]
    U.write_table(rows, path.with_suffix(""), formats=["csv"])


def plot(summary: dict, labels: dict, path: Path, title: str) -> None:
    fig, ax = U.pyplot().subplots(figsize=(7, 4.2))
    for model, color in zip(MODELS, ("tab:blue", "tab:orange")):
        s = summary[model]
        x = np.arange(s["mean"].size)
        for seed_returns in s["returns"]:
            ax.plot(x, seed_returns, color=color, alpha=0.25, lw=0.8)
        ax.fill_between(x, s["min"], s["max"], color=color, alpha=0.18)
        ax.plot(x, s["mean"], color=color, marker="o", lw=2, label=labels[model])
        ax.set_xticks(x)
    tutorial = PETS_TUTORIAL[: summary["pets"]["mean"].size - 1]
    ax.plot(np.arange(1, len(tutorial) + 1), tutorial, color="gray", ls="--", lw=1.2,
            label="PETS tutorial (mbrl-lib; population 500, 20 particles)")
    ax.set_xlabel("trial (0 = random actions)")
    ax.set_ylabel("episode return (max 200)")
    ax.set_ylim(0, 210)
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    U.save_figure(fig, path, dpi=130)


def learning_curves(seeds: int = 3, trials: int = 10, out: str = "runs/learning_curves", *,
                    pets: dict | None = None, overrides: list[str] = (), cady_overrides: list[str] = (), jobs: int = 1,
                    figure: str | Path | None = None, csv_path: str | Path | None = None) -> dict:
    """Run (or resume) every (model, seed), write the figure and CSV; returns the summary dict
    (the JSON line of :func:`main`) with ``"runs"`` (the recipe's rows per run) added."""
    started = time.perf_counter()
    pets = dict(pets or {"population": 200, "particles": 5})
    overrides = list(overrides)
    if torch.cuda.is_available() and not any(o.startswith("device=") for o in overrides):
        overrides.insert(0, "device=cuda")
    jobs_args = [(m, s, trials, [*overrides, *model_overrides(m, pets, cady_overrides)], out)
                 for s in range(seeds) for m in MODELS]
    if jobs > 1:
        with ProcessPoolExecutor(jobs) as pool:
            runs = list(pool.map(run_model, *zip(*jobs_args)))
    else:
        runs = [run_model(*a) for a in jobs_args]
    run_wall = time.perf_counter() - started

    summary = summarise(runs, trials)
    cpu_ms = {m: planner_ms([*overrides, *model_overrides(m, pets, cady_overrides)]) for m in MODELS}
    cpu_ms["pets_full"] = planner_ms([*overrides, *model_overrides("pets", PETS_FULL)])
    pets_cfg = U.compose_recipe("cartpole", [*overrides, *model_overrides("pets", pets)])
    cady_cfg = U.compose_recipe("cartpole", overrides)
    pets_settings = {**{k: pets_cfg.planner[k] for k in ("population", "particles", "horizon", "iterations")},
                     "propagation": pets_cfg.model.propagation, "ensemble": "5 x 3 x 200",
                     "mbrl_lib_tutorial": PETS_FULL}
    cady_settings = {k: cady_cfg.planner[k] for k in ("population", "particles", "horizon", "iterations")}
    labels = {
        "cady": f"CADY (population {cady_settings['population']}, {cady_settings['particles']} particle)",
        "pets": f"PETS 5x3x200 (REDUCED planner: population {pets['population']}, {pets['particles']} particles)",
    }
    if figure is not None:
        plot(summary, labels, Path(figure),
             f"Cartpole, {seeds} seeds: mean, min-max band, seeds faint\n"
             f"PETS planner reduced to population {pets['population']}, {pets['particles']} particles "
             "(mbrl-lib: 500, 20)")
    if csv_path is not None:
        write_csv(runs, Path(csv_path))
    first_200 = {m: next((t for t, v in enumerate(summary[m]["mean"]) if v >= 200), None) for m in MODELS}
    return {
        "cady_returns_mean_by_trial": [round(float(v), 2) for v in summary["cady"]["mean"]],
        "pets_returns_mean_by_trial": [round(float(v), 2) for v in summary["pets"]["mean"]],
        "cady_returns_min_by_trial": [float(v) for v in summary["cady"]["min"]],
        "pets_returns_min_by_trial": [float(v) for v in summary["pets"]["min"]],
        "first_mean_200": first_200,
        "cady_plan_ms": round(summary["cady"]["plan_ms"], 1), "pets_plan_ms": round(summary["pets"]["plan_ms"], 1),
        "plan_cpu_ms_isolated": {k: round(v, 1) for k, v in cpu_ms.items()},
        "cady_settings": cady_settings, "pets_settings": pets_settings,
        "run_wall_s": {m: [round(w, 1) for w in summary[m]["wall_s"]] for m in MODELS},
        "wall_s": round(time.perf_counter() - started, 1), "wall_s_runs_this_call": round(run_wall, 1),
        "seeds": seeds, "trials": trials, "jobs": jobs, "device": "cuda" if "device=cuda" in overrides else "cpu",
        "runs": runs,
    }


def print_tables(result: dict) -> None:
    runs = result["runs"]
    seeds = result["seeds"]
    head = [" ".join(f"{f'{m} s{s}':>7}" for s in range(seeds)) + f" {'mean':>6}" for m in MODELS]
    print(f"{'trial':>5} | " + " | ".join(head) + f" | {'PETS tutorial':>13}")
    by = {(r["model"], r["seed"]): r["rows"] for r in runs}
    for t in range(result["trials"] + 1):
        cells = []
        for m in MODELS:
            cells.append(" ".join(f"{by[(m, s)][t]['train/return']:>7.1f}" for s in range(seeds))
                         + f" {result[f'{m}_returns_mean_by_trial'][t]:>6.1f}")
        ref = PETS_TUTORIAL[t - 1] if 1 <= t <= len(PETS_TUTORIAL) else ""
        print(f"{t:>5} | " + " | ".join(cells) + f" | {ref:>13}")
    cpu = result["plan_cpu_ms_isolated"]
    print(f"\n{'planner':<44} {'in-run wall ms/action':>21} {'isolated CPU ms/call':>20}")
    c, p = result["cady_settings"], result["pets_settings"]
    print(f"{'CADY   pop ' + str(c['population']) + ', ' + str(c['particles']) + ' particle':<44} "
          f"{result['cady_plan_ms']:>21.1f} {cpu['cady']:>20.1f}")
    print(f"{'PETS   pop ' + str(p['population']) + ', ' + str(p['particles']) + ' particles (reduced)':<44} "
          f"{result['pets_plan_ms']:>21.1f} {cpu['pets']:>20.1f}")
    print(f"{'PETS   pop 500, 20 particles (mbrl-lib, not run)':<44} {'-':>21} {cpu['pets_full']:>20.1f}")
    print(f"\nwall time of this call {result['wall_s']:.0f} s; "
          f"per-run wall (cumulative over resumes): {result['run_wall_s']}")


def main() -> None:
    parser = seed_parser(__doc__, out="runs/learning_curves",
                         smoke_help="CI check: 1 seed, 1 tiny trial, outputs under --out", overrides_help="Hydra overrides for both models, e.g. planner.horizon=10")
    parser.add_argument("--pets-population", type=int, default=200)
    parser.add_argument("--pets-particles", type=int, default=5)
    parser.add_argument("--figure", default=None, help="default docs/figures/learning_curves_cartpole.png")
    parser.add_argument("--csv", default=None, help="default docs/results/learning_curves_cartpole.csv")
    args = parser.parse_args()
    overrides, cady_overrides = args.overrides, []
    if args.smoke:
        args.seeds, args.trials, args.pets_population = 1, 1, 30
        overrides, cady_overrides = [*SMOKE_OVERRIDES, *args.overrides], SMOKE_CADY_OVERRIDES
        args.out = args.out or tempfile.mkdtemp(prefix="learning_curves_smoke_")
        args.figure, args.csv = args.figure or f"{args.out}/learning_curves.png", args.csv or f"{args.out}/learning_curves.csv"
    args.out = args.out or "runs/learning_curves"
    args.figure = args.figure or "docs/figures/learning_curves_cartpole.png"
    args.csv = args.csv or "docs/results/learning_curves_cartpole.csv"
    result = learning_curves(args.seeds, args.trials, args.out, overrides=overrides, cady_overrides=cady_overrides,
                             jobs=args.jobs, pets={"population": args.pets_population, "particles": args.pets_particles},
                             figure=args.figure, csv_path=args.csv)
    print_tables(result)
    print(f"figure: {args.figure}; csv: {args.csv}; runs: {args.out}/<model>/seed<k>/")
    print(json.dumps({k: v for k, v in result.items() if k != "runs"}))


if __name__ == "__main__":
    main()
