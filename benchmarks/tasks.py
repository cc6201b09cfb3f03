"""Every registered plannable task through the MBRL recipe: CADY, PETS and the fully wired model.

    python benchmarks/tasks.py [--seeds 3] [--tasks inverted_pendulum,reacher] [--models cady,full]
                               [--trials N] [--jobs 1] [--out runs/tasks] [--figures DIR] [--smoke] [override ...]

A task is plannable when it has a reward (``diff_drive`` has none: it is a system-identification
task, skipped). Each (task, model, seed) is one run of ``recipes/cady_mbrl.py`` with the task's
own config (``recipes/config/<task>.yaml``) and ``resume=true``, in ``<out>/<task>/<model>/seed<k>``:
rerunning the script continues unfinished runs and reloads finished ones (pass a new ``--out``
after changing a setting). The models (:data:`MODELS`, one entry each, so a new variant such as
another mask mode or estimator is one more line):

- ``cady``: the recipe's CADY (f^C -> IG -> p by the paper's map -> f^D with p as soft gates, the
  library's default mask mode ``expected``), CEM population 500, 1 particle;
- ``pets``: the recipe's PETS (5 x 3 x 200 ensemble, TSinf), planner **reduced** as in
  docs/learning_curves.md: CEM population 200 and 5 particles (mbrl-lib: 500 and 20);
- ``full``: the fully wired model: CADY's f^D with ``mask_mode=full`` (all-ones masks; the
  architecture and training of f^C, its weight decay included where a task's config fits f^D
  without it), planned exactly like ``cady``.

These three are the default (:data:`DEFAULT_MODELS`); on request (``--models cady,sample``):
``sample`` (the paper's setting: masks ``M ~ Bernoulli(p)`` drawn per imagined step),
``noise_floor`` (the calibrated estimator), ``shadow`` (p against shadow inputs), ``dropout``
(masks sampled while fitting, the most likely graph when planning), ``expected`` (p as soft gates, named: what ``cady`` was compared
against before it became the default), ``per_feature`` (f^D with the per-input encoder, f^C
dense) and ``members`` (five f^D members, each particle kept on its member, ``tsinf``, five
particles scored by their mean: about 5x the planning).

The score of a trial is its evaluation return (``eval/return``: the mean of the recipe's
fixed-seed evaluation episodes after that trial). Beside them: the mean return of random and of
zero actions on the same evaluation seeds. Prints return by trial per seed and model; the last
line is one JSON object ``{"tasks": {"<name>": {"cady": [...], "pets": [...], "full": [...],
"random": x, "zero_action": x, "seconds": s, "success": {...}}}}`` with medians over seeds per
planner trial (1..T) and ``success`` where the task reports it; with ``--final-episodes K``,
``final``: the median over seeds of each run's last planner scored on K evaluation episodes (the
baselines then on K too). A figure per task,
``tasks_<task>.png``, goes to ``--figures`` (default ``--out``).

``--smoke`` runs each task and model once with tiny settings (one planner trial of 10 steps,
tiny fits and planners) in a temporary folder and checks every number is finite.
"""
from __future__ import annotations

import json
import math
import statistics
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

RECIPES = Path(__file__).resolve().parents[1] / "recipes"
sys.path[:0] = [str(RECIPES), str(Path(__file__).resolve().parent)]
from seed_stats import seed_parser  # noqa: E402  (beside this script)

#: Recipe overrides per model; one more entry is one more model in every table.
MODELS: dict[str, tuple[str, ...]] = {
    "cady": (),
    "pets": ("model=pets", "planner.population=200", "planner.particles=5"),  # REDUCED (mbrl-lib: 500, 20)
    "full": ("model.mask_mode=full", "fit.dynamics_weight_decay=null"),  # f^C: its architecture and its fit
    "sample": ("model.mask_mode=sample",),  # the paper's setting
    "noise_floor": ("model.estimator=noise_floor",),
    "shadow": ("model.estimator=shadow",),  # f^C with shadow inputs, p against the strongest shadow
    "dropout": ("model.mask_mode=dropout",),
    "expected": ("model.mask_mode=expected",),
    "per_feature": ("model.encoder=per_feature", "model.contribution_encoder=dense"),  # f^D per_feature, f^C dense
    "members": ("model.members=5", "model.member_propagation=tsinf", "planner.particles=5"),  # 5 f^D members, their mean
}
#: What a run without --models compares (and --smoke checks); the other entries on request.
DEFAULT_MODELS = ("cady", "pets", "full")
SMOKE = ("trials=1", "task.random_steps=20", "task.max_steps=10", "planner.population=40", "planner.horizon=5",
         "planner.iterations=2", "fit.epochs=1", "eval.episodes=1", "eval.render=false")
SMOKE_CADY = ("model.ig_samples=100", "model.ig_steps=4")
SMOKE_PETS = ("planner.particles=2",)


def get_task(name: str):
    from torchrl_cady.envs import get_task as registered

    return registered(name)


def plannable_tasks() -> list[str]:
    """Registered tasks with a reward and a recipe config, in registry order."""
    from torchrl_cady.envs import TASKS

    return [name for name, task in TASKS.items() if task.reward_fn is not None and (RECIPES / "config" / f"{name}.yaml").exists()]


def compose(task: str, overrides):
    import utils_cady_mbrl as U  # composes with the recipe's schema registered

    return U.compose_recipe(task, overrides)


def run(task: str, model: str, seed: int, out: str, overrides: tuple[str, ...] = ()) -> dict:
    """One recipe run (resumed when its folder holds a checkpoint): its rows."""
    import cady_mbrl

    cfg = compose(task, ["logger.backend=none", "progress=false", f"seed={seed}",
                         f"run_dir={out}/{task}/{model}/seed{seed}", *MODELS[model], *overrides])
    return {"task": task, "model": model, "seed": seed, "rows": cady_mbrl.train(cfg)["rows"]}


def final_evaluation(run_dir: str, episodes: int) -> float:
    """Mean return of ``episodes`` fixed-seed evaluation episodes with a finished run's last
    planner (its f^D from the checkpoint, its config): its score after the last trial."""
    import torch
    from omegaconf import OmegaConf

    import config_schema
    import utils_cady_mbrl as U
    from evaluation import evaluation_episodes

    cfg = config_schema.recipe_config(OmegaConf.load(Path(run_dir) / "config.yaml"))  # older runs: the keys added since filled in
    torch.set_num_threads(cfg.threads)
    task = U.resolve_task(cfg)
    _, f_d = U.make_world_models(cfg, task)
    import run_folder

    f_d.load_state_dict(run_folder.load_checkpoint(Path(run_dir) / "checkpoint.pt")["f_d"])
    env = task.make_env()
    planner = U.make_planner(cfg, f_d, task, env.action_spec)
    env.close()
    row = evaluation_episodes(task, planner, episodes=episodes, seed=cfg.eval.seed, max_steps=cfg.task.max_steps)
    return row["eval/return"]


def baselines(task: str, overrides: tuple[str, ...] = (), episodes: int | None = None) -> dict:
    """Mean return of random and of zero actions on the recipe's evaluation seeds."""
    import torch
    from tensordict.nn import TensorDictModule
    from torchrl.envs.utils import RandomPolicy

    import utils_cady_mbrl as U
    from evaluation import evaluation_episodes

    cfg = compose(task, list(overrides))
    spec = U.resolve_task(cfg)
    action_spec = spec.make_env().action_spec
    zero = TensorDictModule(lambda obs: torch.zeros(*obs.shape[:-1], action_spec.shape[-1]), ["observation"], ["action"])
    episodes = episodes or max(int(cfg.eval.episodes), 1)
    batched = action_spec.expand(episodes, *action_spec.shape)  # the episodes run side by side
    kwargs = dict(episodes=episodes, seed=cfg.eval.seed, max_steps=cfg.task.max_steps)
    return {"random": evaluation_episodes(spec, RandomPolicy(batched), **kwargs)["eval/return"],
            "zero_action": evaluation_episodes(spec, zero, **kwargs)["eval/return"]}


def median_by_trial(runs: list[dict], key: str) -> list[float | None]:
    """Median over seeds of ``key`` for planner trials 1..T (None where no seed has it)."""
    trials = max(len(r["rows"]) for r in runs)
    out = []
    for t in range(1, trials):
        values = [r["rows"][t][key] for r in runs if t < len(r["rows"]) and key in r["rows"][t]]
        out.append(round(statistics.median(values), 3) if values else None)
    return out


def print_table(task: str, runs: list[dict], models: list[str], seeds: list[int]) -> None:
    trials = max(len(r["rows"]) for r in runs)
    by = {(r["model"], r["seed"]): r["rows"] for r in runs}
    header = " | ".join(" ".join(f"{m[:4]} s{s}".rjust(9) for s in seeds) + f" {m[:4]} med".rjust(9) for m in models)
    print(f"\n{task}: evaluation return by trial (trial 0 = random actions, not evaluated)")
    print(f"trial | {header}")
    for t in range(1, trials):
        cells = []
        for m in models:
            values = [by[(m, s)][t].get("eval/return", math.nan) if t < len(by[(m, s)]) else math.nan for s in seeds]
            finite = [v for v in values if math.isfinite(v)]
            med = statistics.median(finite) if finite else math.nan
            cells.append(" ".join(f"{v:9.2f}" for v in values) + f" {med:9.2f}")
        print(f"{t:5d} | " + " | ".join(cells))


def summarise(task: str, runs: list[dict], models: list[str], base: dict, seconds: float) -> dict:
    result = {m: median_by_trial([r for r in runs if r["model"] == m], "eval/return") for m in models}
    result.update(base)
    result["seconds"] = round(seconds, 1)
    if any("eval/success" in row for r in runs for row in r["rows"]):
        result["success"] = {m: median_by_trial([r for r in runs if r["model"] == m], "eval/success") for m in models}
    return result


def plot(task: str, runs: list[dict], models: list[str], base: dict, path: Path) -> None:
    """Median evaluation return by trial per model (band: min-max over seeds), baselines dashed."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    labels = {"cady": "CADY", "pets": "PETS (reduced planner: 200 x 5)", "full": "fully wired (mask_mode=full)"}
    fig, ax = plt.subplots(figsize=(5.5, 3.4))
    for m in models:
        mine = [r for r in runs if r["model"] == m]
        trials = range(1, max(len(r["rows"]) for r in mine))
        values = [[r["rows"][t]["eval/return"] for r in mine if t < len(r["rows"]) and "eval/return" in r["rows"][t]] for t in trials]
        keep = [(t, v) for t, v in zip(trials, values) if v]
        ts = [t for t, _ in keep]
        line, = ax.plot(ts, [statistics.median(v) for _, v in keep], marker="o", ms=3,
                        label=f"{labels.get(m, m)}, {len(mine)} seed{'s' * (len(mine) > 1)}")
        if len(mine) > 1:
            ax.fill_between(ts, [min(v) for _, v in keep], [max(v) for _, v in keep], color=line.get_color(), alpha=0.2)
    for key, style in (("random", ":"), ("zero_action", "--")):
        ax.axhline(base[key], color="grey", ls=style, lw=1, label=key.replace("_", " "))
    ax.set_xlabel("trial")
    ax.set_ylabel("evaluation return")
    ax.set_title(f"{task}: median over seeds, band min-max", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def check_finite(summary: dict) -> list[str]:
    """Every number in the summary, as ``path=value`` for the non-finite ones."""
    bad = []

    def visit(value, path):
        if isinstance(value, dict):
            for k, v in value.items():
                visit(v, f"{path}.{k}")
        elif isinstance(value, list):
            for i, v in enumerate(value):
                visit(v, f"{path}[{i}]")
        elif value is None or not math.isfinite(value):
            bad.append(f"{path}={value}")

    visit(summary, "tasks")
    return bad


def main(argv=None) -> dict:
    parser = seed_parser(__doc__, out="runs/tasks", trials=None,
                         trials_help="planner trials (default: each task config's)",
                         smoke_help="one tiny run per task and model; check all values are finite",
                         overrides_help="Hydra overrides for every run, e.g. eval.episodes=10")
    parser.add_argument("--tasks", default=None, help="comma-separated task names (default: every plannable one)")
    parser.add_argument("--models", "--modes", dest="models", default=",".join(DEFAULT_MODELS),
                        help=f"comma-separated entries of MODELS ({', '.join(MODELS)}; default "
                             f"{','.join(DEFAULT_MODELS)})")
    parser.add_argument("--final-episodes", type=int, default=0,
                        help="also score each run's last planner on this many evaluation episodes ('final'; baselines on as many)")
    parser.add_argument("--figures", default=None, help="folder of the per-task figures (default: --out)")
    parser.add_argument("--seed-offset", type=int, default=0, help="first seed (seeds offset .. offset + seeds - 1)")
    args = parser.parse_args(argv)
    args.out = args.out or "runs/tasks"

    tasks = args.tasks.split(",") if args.tasks else plannable_tasks()
    models = args.models.split(",")
    unknown = [m for m in models if m not in MODELS]
    if unknown:
        parser.error(f"unknown models {unknown}; MODELS has {list(MODELS)}")
    seeds = list(range(args.seed_offset, args.seed_offset + (1 if args.smoke else args.seeds)))
    overrides = tuple(args.overrides) + ((f"trials={args.trials}",) if args.trials is not None else ())
    out = tempfile.mkdtemp(prefix="tasks_smoke_") if args.smoke else args.out
    from torchrl_cady.envs import TASKS

    print(f"skipped (no reward: system identification only): {[n for n, t in TASKS.items() if t.reward_fn is None]}")
    print(f"models: cady (CEM 500 x 1 particle); pets: 5 x 3 x 200 ensemble, CEM REDUCED to population 200, "
          f"5 particles (mbrl-lib: 500, 20); full: f^D with mask_mode=full (f^C's architecture)")

    summary = {}
    for task in tasks:
        started = time.perf_counter()
        jobs = []
        for m in models:
            extra = ("resume=true",) + overrides
            if args.smoke:
                extra = SMOKE + (SMOKE_PETS if m == "pets" else SMOKE_CADY) + overrides
            jobs += [(task, m, s, out, extra) for s in seeds]
        with ProcessPoolExecutor(args.jobs) if args.jobs > 1 else _Serial() as pool:
            runs = list(pool.map(run, *zip(*jobs)))
        base = baselines(task, SMOKE if args.smoke else overrides, args.final_episodes or None)
        summary[task] = summarise(task, runs, models, base, time.perf_counter() - started)
        if args.final_episodes:
            final = {m: [final_evaluation(f"{out}/{task}/{m}/seed{s}", args.final_episodes) for s in seeds] for m in models}
            summary[task]["final"] = {m: round(statistics.median(v), 3) for m, v in final.items()}
            print(f"after the last trial, mean of {args.final_episodes} evaluation episodes per seed: "
                  f"{ {m: [round(x, 2) for x in v] for m, v in final.items()} }")
        print_table(task, runs, models, seeds)
        if not args.smoke:
            plot(task, runs, models, base, Path(args.figures or out) / f"tasks_{task}.png")
        print(f"random actions {base['random']:.2f}, zero actions {base['zero_action']:.2f}; "
              f"{summary[task]['seconds']:.0f} s", flush=True)
        if args.smoke:  # a real episode: the planner trial ran its 10 steps, unless the env itself ended it
            steps = {r["model"]: r["rows"][-1]["train/episode_length"] for r in runs}
            print(f"smoke: planner-trial episode length per model {steps}")
            # a task that terminates (the pendulum falls) may end an untrained planner's episode early
            short = {m: n for m, n in steps.items() if n < 10 and (n < 1 or get_task(task).termination_fn is None)}
            if short:
                raise SystemExit(f"{task}: a planner-trial episode shorter than 10 steps: {short}")
    result = {"tasks": summary}
    if args.smoke:
        bad = check_finite(result)
        if bad:
            print(json.dumps(result))
            raise SystemExit(f"non-finite values: {bad}")
    print(json.dumps(result))
    return result


class _Serial:
    """``ProcessPoolExecutor``'s ``map`` in this process (``--jobs 1``)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def map(self, fn, *iterables):
        return map(fn, *iterables)


if __name__ == "__main__":
    main()
