"""The evidence grid: every plannable task x (CADY, the fully wired model, PETS) x training seeds,
and the paper's robustness experiments on Cartpole and Pusher from those same trained models.

    python benchmarks/grid.py                      # every missing cell, on a local Ray bound to 127.0.0.1
    python benchmarks/grid.py --plan               # each missing cell's expected cost; runs nothing
    python benchmarks/grid.py --budget-hours 2     # the cheapest missing units first, as many as fit
    python benchmarks/grid.py --address auto       # the same grid on a running Ray cluster
    python benchmarks/grid.py --tasks cartpole --seeds 3 --jobs 2
    python benchmarks/grid.py --smoke              # tiny sizes, every task and model, in a temporary folder

A *unit* is one training run of the model-based RL recipe (task, model, seed: the task's own config
with ``benchmarks/tasks.py``'s ``MODELS`` overrides, in ``<runs>/<task>/<model>/seed<k>``, resumed
when cut) followed, on Cartpole and Pusher, by its robustness episodes: nominal, each modelled
state variable frozen at its last value from 10% of the episode on, and observation noise
N(0, 0.05), with the paper's repetitions (5 episodes per frozen variable, 20 noisy) on the same
episode seeds for every model; ``cady_fixed`` plans with the CADY unit's f^D under its most
likely graph (the paper's fixed-graph ablation). Units run as Ray tasks through
``recipes/sweep.py``'s runner, one CPU each.

Every finished *cell* (a unit's training result, one robustness condition of one model and seed)
is one JSON file under ``--data`` (committed: ``docs/results/grid``), with the settings it ran
under and the code version; a unit's f^D of a robustness task is saved beside it, so another
machine evaluates it without retraining. A rerun skips every cell whose file exists with the same
settings, so the grid fills over several runs on several machines, and a finished grid reruns
nothing. The result records (``docs/results/data``, read by ``benchmarks/summary.py``) are rebuilt
from the cells at the end of every run (``--records`` rebuilds them alone).

The last line is one JSON object: the cells done and missing, the seconds spent, and the records written.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

# Read by Ray when it is imported: the local Ray of sweep.run_calls stays on 127.0.0.1 (recipes/ray_loopback.py).
os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")

import tasks as T  # noqa: E402  (beside this script: the recipe's models, composition and baselines)

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "docs" / "results" / "grid"
RECORDS = ROOT / "docs" / "results" / "data"
CLAIMS_PAGE = ROOT / "docs" / "results" / "robustness_claims.md"
GRID_MODELS = ("cady", "full", "pets")
ROBUST_TASKS = ("cartpole", "pusher")
ROBUST_MODELS = ("cady", "cady_fixed", "full", "pets")
#: Episodes per condition: the paper's 5 per frozen variable and 20 noisy; 10 nominal references.
REPS = {"nominal": 10, "frozen": 5, "noise": 20}
NOISE_VARIANCE = 0.05  # the paper's N(0, 0.05)
FROZEN_FRACTION = 0.1  # frozen from step floor(0.1 * max_steps)
EPISODE_SEED = 3_000_000  # robustness episode r runs on env seed EPISODE_SEED + r, for every model and training seed
LAST_TRIALS = 5  # a training cell's score: the mean evaluation return of its last 5 planner trials
#: The defaults a result depends on; a record keeps their values at measurement time, so the
#: at-a-glance page marks it stale once one changes (``records.is_stale``).
DEPENDS_ON = ("model.mask_mode", "model.estimator", "model.ig_data", "model.members", "planner.objective",
              "planner.population", "planner.horizon", "planner.iterations", "planner.particles",
              "fit.lr_schedule", "fit.patience", "fit.weight_decay", "fit.dynamics_weight_decay", "fit.epochs",
              "trials", "task.max_steps", "eval.episodes")
#: The wheeled robot's control-gain interventions (``recipes/robustness.py experiment=intervention``),
#: CADY's f^D with the library's default mask mode; one unit per training seed.
INTERVENTION = ("experiment=intervention", "diff_drive.cady_mask_mode=expected")
SMOKE_REPS = {"nominal": 1, "frozen": 1, "noise": 1}
SMOKE_FROZEN = 2  # smoke: only the first two state variables are frozen


@dataclass(frozen=True)
class Unit:
    task: str
    model: str
    seed: int

    @property
    def name(self) -> str:
        return f"{self.task}/{self.model}/seed{self.seed}"


def code_version() -> str:
    """``git describe`` of the checkout (``-dirty`` when the library or the recipes have uncommitted changes)."""
    import subprocess

    def git(*args):
        return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True).stdout.strip()

    version = git("describe", "--always", "--tags") or "unknown"
    return version + ("-dirty" if git("status", "--porcelain", "torchrl_cady", "recipes", "benchmarks") else "")


def unit_overrides(unit: Unit, smoke: bool) -> tuple[str, ...]:
    extra = T.MODELS[unit.model]
    if smoke:
        extra = extra + T.SMOKE + (T.SMOKE_PETS if unit.model == "pets" else T.SMOKE_CADY)
    return tuple(extra)


def settings_digest(settings: dict) -> str:
    return hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:16]


# --- cells on disk -----------------------------------------------------------------------------
class Cells:
    """One JSON file per cell under ``root``: ``<task>/<model>/seed<k>__<cell>.json``."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)

    def path(self, unit: Unit, cell: str, model: str | None = None) -> Path:
        return self.root / unit.task / (model or unit.model) / f"seed{unit.seed}__{cell}.json"

    def done(self, unit: Unit, cell: str, settings: dict, model: str | None = None) -> dict | None:
        path = self.path(unit, cell, model)
        if not path.exists():
            return None
        row = json.loads(path.read_text())
        return row if row.get("settings_digest") == settings_digest(settings) else None

    def write(self, unit: Unit, cell: str, settings: dict, result: dict, model: str | None = None) -> dict:
        row = {"task": unit.task, "model": model or unit.model, "seed": unit.seed, "cell": cell,
               "settings": settings, "settings_digest": settings_digest(settings), "code_version": code_version(),
               "date": time.strftime("%Y-%m-%d", time.gmtime()), **result}
        from checkpoint_file import atomic_write_text  # the recipes' atomic writer

        path = self.path(unit, cell, model)
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(json.dumps(row, indent=1, sort_keys=True) + "\n", path)
        return row

    def all(self) -> list[dict]:
        return [json.loads(p.read_text()) for p in sorted(self.root.glob("*/*/seed*__*.json"))]


# --- what a unit does --------------------------------------------------------------------------
def conditions(task_name: str, smoke: bool) -> dict[str, int]:
    """Robustness condition -> episodes: ``nominal``, ``frozen_<observation index>`` per modelled state variable, ``noise``."""
    task = T.get_task(task_name)
    index = list(task.modelled_index) if task.modelled_index is not None else list(range(len(task.state_names)))
    reps = SMOKE_REPS if smoke else REPS
    frozen = index[:SMOKE_FROZEN] if smoke else index
    return {"nominal": reps["nominal"], **{f"frozen_{i}": reps["frozen"] for i in frozen}, "noise": reps["noise"]}


def train_settings(unit: Unit, smoke: bool) -> dict:
    return {"kind": "train", "overrides": list(unit_overrides(unit, smoke))}


def robust_settings(unit: Unit, model: str, condition: str, reps: int, smoke: bool) -> dict:
    return {"kind": "robust", "train": train_settings(unit, smoke), "model": model, "condition": condition,
            "reps": reps, "episode_seed": EPISODE_SEED, "noise_variance": NOISE_VARIANCE,
            "frozen_fraction": FROZEN_FRACTION}


def unit_cells(unit: Unit, smoke: bool) -> list[tuple[str, str, dict]]:
    """``(model, cell, settings)`` of every cell of ``unit``: its training, then its robustness episodes."""
    if unit.model == "intervention":
        return [("intervention", "intervention", {"kind": "intervention", "overrides": list(INTERVENTION),
                                                  "setting": "reduced" if smoke else "full"})]
    cells = [(unit.model, "train", train_settings(unit, smoke))]
    if unit.task in ROBUST_TASKS:
        models = [unit.model] + (["cady_fixed"] if unit.model == "cady" else [])
        for model in models:
            for condition, reps in conditions(unit.task, smoke).items():
                cells.append((model, condition, robust_settings(unit, model, condition, reps, smoke)))
    return cells


def missing_cells(unit: Unit, store: Cells, smoke: bool) -> list[tuple[str, str, dict]]:
    return [c for c in unit_cells(unit, smoke) if store.done(unit, c[1], c[2], model=c[0]) is None]


def run_unit(unit: Unit, runs_root: str, data_root: str, smoke: bool) -> dict:
    """Train ``unit`` (or resume its run), then its missing robustness cells; each cell's file as it finishes."""
    import torch

    torch.set_num_threads(1)
    store, started = Cells(Path(data_root)), time.perf_counter()
    todo = missing_cells(unit, store, smoke)
    run_dir = Path(runs_root) / unit.task / unit.model / f"seed{unit.seed}"
    if todo and unit.model == "intervention":
        store.write(unit, "intervention", todo[0][2], intervention_result(unit.seed, run_dir, smoke))
        return {"unit": unit.name, "cells": 1, "wall_s": time.perf_counter() - started}
    if todo and todo[0][1] == "train":
        extra = unit_overrides(unit, smoke)[len(T.MODELS[unit.model]):]  # tasks.run adds the model's own
        rows = T.run(unit.task, unit.model, unit.seed, runs_root, extra + (("resume=true",) if not smoke else ()))["rows"]
        store.write(unit, "train", train_settings(unit, smoke), {**train_result(rows), "defaults": defaults(unit.task)})
        if unit.task in ROBUST_TASKS:
            save_model(run_dir, store.path(unit, "model").with_suffix(".pt"))
        todo = todo[1:]
    if todo:
        train_cfg, task, f_d = load_model(store.path(unit, "model").with_suffix(".pt"))
        for model, condition, settings in todo:
            result = robust_episodes(train_cfg, task, f_d, model, condition, settings["reps"])
            store.write(unit, condition, settings, result, model=model)
    return {"unit": unit.name, "cells": len(todo) + (1 if todo else 0), "wall_s": time.perf_counter() - started}


def intervention_result(seed: int, out_dir: Path, smoke: bool) -> dict:
    """The intervention experiment's cells for one training seed (its models fitted on that seed's
    nominal missions), through the robustness recipe."""
    import robustness
    import utils_cady_mbrl as U

    overrides = [*INTERVENTION, f"seed={seed}", f"out_dir={out_dir}", "progress=false", "device=cpu"]
    cfg = U.compose_recipe("robustness", overrides + (["setting=reduced"] if smoke else []))
    started = time.perf_counter()
    rows = robustness.run(cfg)["cells"]
    return {"rows": rows, "wall_s": time.perf_counter() - started}


def train_result(rows: list[dict]) -> dict:
    """A training run's per-trial evaluation returns, its score and its measured costs."""
    planner_rows = [r for r in rows if r["trial"] >= 1]
    returns = [r.get("eval/return", r["train/return"]) for r in planner_rows]
    last = returns[-LAST_TRIALS:]
    return {"eval_returns": returns, "score": sum(last) / len(last), "random_return": rows[0]["train/return"],
            "cost": {"trial_s": [r.get("time/trial_s") for r in rows],
                     "plan_ms_per_action": statistics.median(r["time/plan_ms_per_action"] for r in planner_rows),
                     "wall_s": rows[-1].get("time/wall_s")}}


def defaults(task_name: str) -> dict:
    """The task config's values of :data:`DEPENDS_ON` today, as ``records``' ``depends_on`` entries."""
    from omegaconf import OmegaConf

    cfg = OmegaConf.to_container(T.compose(task_name, []), resolve=True)
    out = {}
    for key in DEPENDS_ON:
        node = cfg
        for part in key.split("."):
            node = node.get(part, KeyError) if isinstance(node, dict) else KeyError
        if node is not KeyError:
            out[f"{task_name}:{key}"] = node
    return out


def save_model(run_dir: Path, path: Path) -> None:
    """The run's last f^D and its resolved config, tensors and plain data (``torch.load(weights_only=True)`` reads it)."""
    import io

    import torch
    from omegaconf import OmegaConf

    import run_folder
    from checkpoint_file import atomic_write_bytes

    ckpt = run_folder.load_checkpoint(run_dir / "checkpoint.pt")
    config = OmegaConf.to_container(OmegaConf.create(ckpt["config"]), resolve=True)
    buffer = io.BytesIO()
    torch.save({"config": config, "f_d": ckpt["f_d"]}, buffer)
    atomic_write_bytes(buffer.getvalue(), path)


def load_model(path: Path):
    import torch
    from omegaconf import OmegaConf

    import utils_cady_mbrl as U

    saved = torch.load(path, weights_only=True)
    cfg = OmegaConf.create(saved["config"])
    cfg.device = "cpu"
    task = U.resolve_task(cfg)
    _, f_d = U.make_world_models(cfg, task)
    f_d.load_state_dict(saved["f_d"])
    return cfg, task, f_d.eval()


def robust_episodes(train_cfg, task, f_d, model: str, condition: str, reps: int) -> dict:
    """``reps`` episodes of the trained planner under ``condition`` (the env's true reward): their returns."""
    import copy

    import utils_robustness as R

    if model == "cady_fixed":  # the paper's ablation: the same f^D planning with its most likely graph
        f_d = copy.deepcopy(f_d)
        f_d.mask_mode = "most_likely"
    max_steps = int(train_cfg.task.max_steps)
    returns, steps, started = [], [], time.perf_counter()
    for rep in range(reps):
        seed = EPISODE_SEED + rep
        env = task.make_env(seed=seed)
        planner = R.make_eval_planner(train_cfg, f_d, task, env.action_spec, {})
        transform = R.perturbation(condition, max_steps=max_steps, fraction=FROZEN_FRACTION,
                                   variance=NOISE_VARIANCE, seed=seed)
        rollout = R.run_episode(R.with_transforms(env, transform, planner.make_tensordict_primer()), planner,
                                max_steps, seed)
        returns.append(rollout["next", "reward"].sum().item())
        steps.append(rollout.numel())
        env.close()
    return {"returns": returns, "steps": steps, "wall_s": time.perf_counter() - started}


# --- costs ---------------------------------------------------------------------------------------
def expected_cost(unit: Unit, store: Cells, runs_root: Path, smoke: bool, probes: dict) -> float:
    """Seconds the unit's missing cells are expected to take, from measured per-step costs: the
    unit's own finished trials or another seed's training of the same task and model, else a probe
    of the planner (``probe_plan_s``) times the episodes' steps plus the same for the fits."""
    todo = missing_cells(unit, store, smoke)
    if not todo:
        return 0.0
    if unit.model == "intervention":  # another seed's time, or unmeasured (nan)
        done = [c["wall_s"] for c in store.all() if c["cell"] == "intervention"]
        return statistics.median(done) if done else math.nan
    measured = [c for c in store.all() if c["task"] == unit.task and c["model"] == unit.model and c["cell"] == "train"]
    cfg = T.compose(unit.task, list(unit_overrides(unit, smoke)))
    steps, trials = int(cfg.task.max_steps), int(cfg.trials)
    if measured:
        plan_s = statistics.median(c["cost"]["plan_ms_per_action"] for c in measured) / 1000
        train_s = statistics.median(sum(t for t in c["cost"]["trial_s"] if t) for c in measured)
    else:
        key = f"{unit.task}/{unit.model}"
        if key not in probes:
            probes[key] = probe_plan_s(unit, smoke)
        plan_s = probes[key]
        # the training episode and the evaluation episodes of every trial; fits are not probed
        train_s = trials * steps * (1 + int(cfg.eval.episodes)) * plan_s
    done = run_progress(runs_root / unit.task / unit.model / f"seed{unit.seed}")
    cost = 0.0
    for model, cell, settings in todo:
        if cell == "train":
            cost += train_s * (1 - done / max(trials, 1))
        else:
            cost += settings["reps"] * steps * plan_s
    return cost


def run_progress(run_dir: Path) -> int:
    """Planner trials a cut run already finished (0 without one)."""
    path = run_dir / "metrics.json"
    return max((r["trial"] for r in json.loads(path.read_text())), default=0) if path.exists() else 0


def probe_plan_s(unit: Unit, smoke: bool, calls: int = 3) -> float:
    """Seconds per planner call of the unit's planner over an untrained model (the first call not timed)."""
    import torch

    import utils_cady_mbrl as U

    torch.set_num_threads(1)
    cfg = T.compose(unit.task, list(unit_overrides(unit, smoke)))
    task = U.resolve_task(cfg)
    env = task.make_env(seed=0)
    _, f_d = U.make_world_models(cfg, task)
    planner = U.make_planner(cfg, f_d, task, env.action_spec)
    td = env.reset()
    with torch.no_grad():
        planner(td.clone())
        started = time.perf_counter()
        for _ in range(calls):
            planner(td.clone())
    env.close()
    return (time.perf_counter() - started) / calls


def profile(runs_root: Path, tasks: list[str], models: list[str]) -> dict:
    """Where a planner trial's time goes, from the runs' own metrics (every finished planner trial of
    every seed): refits (f^C, its structure and f^D; PETS's ensemble), the training episode, the
    evaluation episodes, and the rest (checkpoint, structure scoring), in seconds per trial."""
    out = {}
    for task in tasks:
        for model in models:
            rows = [r for path in sorted((runs_root / task / model).glob("seed*/metrics.json"))
                    for r in json.loads(path.read_text()) if r["trial"] >= 1 and "time/trial_s" in r]
            if not rows:
                continue
            fit = statistics.fmean(r.get("time/fit_s", 0.0) for r in rows)
            evaluation = statistics.fmean(r.get("time/eval_s", 0.0) for r in rows)
            trial = statistics.fmean(r["time/trial_s"] for r in rows)
            steps = statistics.fmean(r["train/episode_length"] for r in rows)
            episode = statistics.fmean(r["time/plan_ms_per_action"] for r in rows) * steps / 1000
            out[f"{task}/{model}"] = {"trials": len(rows), "trial_s": trial, "fit_s": fit, "episode_s": episode,
                                      "eval_s": evaluation, "rest_s": trial - fit - episode - evaluation}
    if out:
        print(f"{'task/model':28s} {'trials':>6s} {'trial s':>8s} {'fits':>7s} {'episode':>8s} {'eval':>7s} {'rest':>7s}")
        for name, p in out.items():
            print(f"{name:28s} {p['trials']:6d} {p['trial_s']:8.1f} " + " ".join(
                f"{p[k]:6.1f}s" + ("" if k == "rest_s" else "") for k in ("fit_s", "episode_s", "eval_s", "rest_s")))
    return out


# --- records -------------------------------------------------------------------------------------
def build_records(store: Cells, records_root: Path, claims_path: Path) -> list[Path]:
    """Rebuild the result records from the cells (``records_from_cells``), then the claims table from
    every record under ``records_root``."""
    import records

    written = [records.write_record(record, root=records_root) for record in records_from_cells(store.all())]
    claims_path.parent.mkdir(parents=True, exist_ok=True)
    claims_path.write_text(claims_markdown(claims(records.load_records(records_root))))
    return written


def _versions(cells: list[dict]) -> str:
    return ", ".join(sorted({c["code_version"] for c in cells}))


COMMAND = "python benchmarks/grid.py"


def records_from_cells(cells: list[dict]) -> list[dict]:
    """The result records of the cells: per (task, model) the training score; per (task, model) and
    robustness condition the return (``nominal``) or its change against the same model's nominal
    episodes of the same seed, in % (each frozen variable, ``frozen``: their mean, ``noise:0.05``);
    ``fixed_graph``: the most likely graph's return against the distribution's, pooled over every
    condition, in %; the interventions' one-step errors. Per seed the mean over its episodes."""
    out, by = [], {}
    for c in cells:
        by.setdefault((c["task"], c["model"], c["cell"]), []).append(c)
    for key in sorted(by):
        by[key].sort(key=lambda c: c["seed"])
    pairs = sorted({(task, model) for task, model, cell in by if cell != "intervention"})
    for task, model in pairs:
        trained = by.get((task, "cady" if model == "cady_fixed" else model, "train"), [])
        mine = [c for (t, m, _), group in by.items() if (t, m) == (task, model) for c in group]
        base = {"task": task, "model": model, "code_version": _versions(mine), "date": max(c["date"] for c in mine),
                "command": COMMAND, "overrides": list(T.MODELS.get(model, T.MODELS["cady"])),
                "depends_on": trained[0].get("defaults", {}) if trained else {}}
        if model == "pets":
            base["reduction"] = "PETS planner 200 x 5 particles (paper 500 x 20)"
        if (task, model, "train") in by:
            out.append({**base, "family": "task_return", "condition": None, "page": "tasks.md", "higher_is_better": True,
                        "metric": f"eval return, mean over the last {LAST_TRIALS} planner trials",
                        "values": {str(c["seed"]): c["score"] for c in by[task, model, "train"]}})
        out += robustness_records(task, model, by, base)
    for task, model, cell in sorted(by):
        if cell == "intervention":
            out += intervention_records(by[task, model, cell])
    return out


def _change(x: list[float], ref: list[float]) -> float:
    return 100 * (statistics.fmean(x) - statistics.fmean(ref)) / abs(statistics.fmean(ref))


def robustness_records(task: str, model: str, by: dict, base: dict) -> list[dict]:
    """See :func:`records_from_cells`."""
    nominal = {c["seed"]: c["returns"] for c in by.get((task, model, "nominal"), [])}
    if not nominal:
        return []
    row = {**base, "family": "robustness", "page": "results.md", "higher_is_better": True}
    out = [{**row, "condition": "nominal", "metric": "return, nominal episodes",
            "values": {str(s): statistics.fmean(r) for s, r in nominal.items()},
            "episodes": {str(s): r for s, r in nominal.items()}}]
    frozen: dict[str, list[float]] = {}
    for (t, m, cell), group in sorted(by.items()):
        if (t, m) != (task, model) or not (cell.startswith("frozen_") or cell == "noise"):
            continue
        group = [c for c in group if c["seed"] in nominal]
        if not group:
            continue
        values = {str(c["seed"]): _change(c["returns"], nominal[c["seed"]]) for c in group}
        if cell == "noise":
            condition, metric = f"noise:{NOISE_VARIANCE}", f"observation noise N(0, {NOISE_VARIANCE}): change of the return, % of nominal"
        else:
            name = variable_name(task, int(cell.split("_")[1]))
            condition, metric = f"frozen:{name}", f"{name} frozen: change of the return, % of nominal"
            for seed, v in values.items():
                frozen.setdefault(seed, []).append(v)
        out.append({**row, "condition": condition, "metric": metric, "values": values,
                    "episodes": {str(c["seed"]): c["returns"] for c in group},
                    "reference": f"robustness/{task}/{model}__nominal.json"})
    if frozen:
        out.append({**row, "condition": "frozen", "reference": f"robustness/{task}/{model}__nominal.json",
                    "metric": "frozen sensor: mean change of the return over the frozen variables, % of nominal",
                    "values": {s: statistics.fmean(v) for s, v in frozen.items()}})
    if model == "cady_fixed":
        pooled = {}
        for (t, m, cell), group in by.items():
            if t == task and m == "cady_fixed" and cell != "train":
                for c in group:
                    ref = [x for x in by.get((task, "cady", cell), []) if x["seed"] == c["seed"]]
                    if ref:
                        pooled.setdefault(c["seed"], ([], []))
                        pooled[c["seed"]][0].extend(c["returns"])
                        pooled[c["seed"]][1].extend(ref[0]["returns"])
        if pooled:
            out.append({**row, "condition": "fixed_graph",
                        "metric": "most likely graph: change of the return against the distribution's, pooled over "
                                  "every condition, %",
                        "values": {str(s): _change(x, ref) for s, (x, ref) in sorted(pooled.items())}})
    return out


def intervention_records(group: list[dict]) -> list[dict]:
    """Per model and gain schedule: the one-step MSE after the intervention over the MSE before it
    (per training seed, the ratio of their means over its episodes), fine-tuned on the recent
    trajectory and (``...,not_finetuned``) without."""
    by: dict = {}
    for c in group:
        for row in c["rows"]:
            for key, suffix in (("mse_finetuned", ""), ("mse_after", ",not_finetuned")):
                entry = by.setdefault((row["model"], row["gains"], suffix), {}).setdefault(str(c["seed"]), ([], []))
                entry[0].append(row[key])
                entry[1].append(row["mse_before"])
    out = []
    for (model, gains, suffix), seeds in sorted(by.items()):
        v, w = gains.split("x")
        out.append({"family": "intervention", "task": "diff_drive", "model": model, "page": "results.md",
                    "condition": f"gain:v={v},omega={w}{suffix}", "higher_is_better": False,
                    "metric": "one-step MSE " + ("without fine-tuning" if suffix else "after fine-tuning")
                              + " / before the intervention",
                    "values": {s: statistics.fmean(a) / statistics.fmean(b) for s, (a, b) in seeds.items()},
                    "overrides": list(INTERVENTION),
                    "depends_on": {"robustness:intervention.finetune.lr_schedule": "constant",
                                   "library:CADYWorldModel.mask_mode": "expected"} if model == "cady" else
                                  {"robustness:intervention.finetune.lr_schedule": "constant"},
                    "code_version": _versions(group), "date": max(c["date"] for c in group), "command": COMMAND})
    return out


def variable_name(task_name: str, index: int) -> str:
    task = T.get_task(task_name)
    modelled = list(task.modelled_index) if task.modelled_index is not None else list(range(len(task.state_names)))
    return task.state_names[modelled.index(index)]


# --- the paper's claims --------------------------------------------------------------------------
#: claim -> (task, what is compared, the paper's figure)
CLAIMS = {
    "frozen sensor, Cartpole": ("cartpole", "frozen", "CADY's degradation 1.6 points lower than PETS's"),
    "frozen sensor, Pusher": ("pusher", "frozen", "CADY's degradation 6.1 points lower than PETS's"),
    "observation noise, Cartpole": ("cartpole", "noise", "CADY's degradation 1.2 points lower than PETS's"),
    "observation noise, Pusher": ("pusher", "noise", "CADY's degradation 13 points lower than PETS's"),
    "fixed graph, Cartpole": ("cartpole", "fixed", "a fixed graph loses 3.2% against the distribution"),
    "fixed graph, Pusher": ("pusher", "fixed", "a fixed graph loses 5.8% against the distribution"),
}


def grid_values(records_: list[dict], task: str, model: str, condition: str) -> dict[str, float]:
    """The per-seed values of the grid's record for (task, model, condition), or {}."""
    for r in records_:
        if (r["command"] == COMMAND and r["family"] == "robustness" and (r["task"], r["model"], r["condition"])
                == (task, model, condition)):
            return r["values"]
    return {}


def difference_ci(x: list[float], y: list[float], *, confidence: float = 0.95, seed: int = 0) -> tuple[float, float, float]:
    """mean(x) - mean(y) and a percentile bootstrap interval of it, each sample resampled on its own
    (``scipy.stats.bootstrap``, 9,999 resamples); one value each: the interval is the point."""
    import numpy as np
    from scipy.stats import bootstrap

    diff = statistics.fmean(x) - statistics.fmean(y)
    if len(x) < 2 or len(y) < 2 or (len(set(x)) == 1 and len(set(y)) == 1):
        return diff, diff, diff
    result = bootstrap((np.asarray(x), np.asarray(y)), lambda a, b, axis=-1: a.mean(axis) - b.mean(axis),
                       n_resamples=9999, confidence_level=confidence, method="percentile",
                       rng=np.random.default_rng(seed))
    return diff, float(result.confidence_interval.low), float(result.confidence_interval.high)


def verdict(low: float, high: float, n: int) -> str:
    """``holds`` when the interval lies above 0, ``does not hold`` below it, else inconclusive."""
    if low > 0:
        return "holds"
    if high < 0:
        return "does not hold"
    return f"inconclusive at {n} seeds"


def claims(records_: list[dict]) -> list[dict]:
    """Each paper claim's measured effect (in points of relative return), its interval and verdict;
    a claim without the records it needs says so."""
    import records

    rows = []
    for claim, (task, kind, paper) in CLAIMS.items():
        if kind == "fixed":
            loss = grid_values(records_, task, "cady_fixed", "fixed_graph")
            row = {"claim": claim, "paper": paper, "seeds": len(loss)}
            if loss:  # the claim holds when the fixed graph's change is negative: its interval below 0
                mean, low, high = records.mean_ci(list(loss.values()))
                row.update(effect=mean, low=low, high=high, verdict=verdict(-high, -low, len(loss)),
                           measured="the most likely graph's return against the distribution's, %")
        else:
            condition = "frozen" if kind == "frozen" else f"noise:{NOISE_VARIANCE}"
            cady, pets = (grid_values(records_, task, m, condition) for m in ("cady", "pets"))
            row = {"claim": claim, "paper": paper, "seeds": min(len(cady), len(pets))}
            if cady and pets:
                mean, low, high = difference_ci(list(cady.values()), list(pets.values()))
                row.update(effect=mean, low=low, high=high, verdict=verdict(low, high, row["seeds"]),
                           measured="CADY's change minus PETS's, points of % of nominal (> 0: CADY degrades less)")
        rows.append(row)
    return rows


def claims_markdown(rows: list[dict]) -> str:
    """The claims as a markdown table (the robustness page includes it)."""
    lines = ["| claim | the paper | measured (points) | 95% interval | seeds | verdict |", "|---|---|---|---|---|---|"]
    for r in rows:
        if "effect" in r:
            lines.append(f"| {r['claim']} | {r['paper']} | {r['effect']:+.1f} ({r['measured']}) | "
                         f"[{r['low']:+.1f}, {r['high']:+.1f}] | {r['seeds']} | {r['verdict']} |")
        else:
            lines.append(f"| {r['claim']} | {r['paper']} | missing | | 0 | not measured yet |")
    return "\n".join(lines) + "\n"


# --- the driver ----------------------------------------------------------------------------------
def plan_units(tasks: list[str], models: list[str], seeds: list[int]) -> list[Unit]:
    return [Unit(t, m, s) for t in tasks for m in models for s in seeds]


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", default=None, help="comma-separated task names (default: every plannable one)")
    parser.add_argument("--models", default=",".join(GRID_MODELS), help="comma-separated (default: cady,full,pets)")
    parser.add_argument("--seeds", type=int, default=3, help="training seeds 0 .. N-1 (default 3)")
    parser.add_argument("--runs", default=None, help="folder of the training runs (default runs/grid)")
    parser.add_argument("--data", default=None, help="folder of the cell files (default docs/results/grid)")
    parser.add_argument("--records-root", default=None, help="folder of the result records (default docs/results/data)")
    parser.add_argument("--claims", default=None, help="the claims table written with the records "
                                                       "(default docs/results/robustness_claims.md)")
    parser.add_argument("--plan", action="store_true", help="print each missing cell's expected cost; run nothing")
    parser.add_argument("--records", action="store_true", help="rebuild the records from the cells; run nothing")
    parser.add_argument("--profile", action="store_true",
                        help="where a planner trial's time goes, from the training runs' metrics; run nothing")
    parser.add_argument("--budget-hours", type=float, default=None, help="run the cheapest missing units that fit")
    parser.add_argument("--jobs", type=int, default=1, help="units at a time on the local Ray (default 1)")
    parser.add_argument("--address", default=None, help="a Ray cluster's address (auto: the running one)")
    parser.add_argument("--interventions", action=argparse.BooleanOptionalAction, default=True,
                        help="the wheeled robot's interventions, one unit per seed (default on)")
    parser.add_argument("--smoke", action="store_true", help="tiny sizes, every task and model, in a temporary folder")
    args = parser.parse_args(argv)
    started = time.perf_counter()

    tasks = args.tasks.split(",") if args.tasks else T.plannable_tasks()
    models = args.models.split(",")
    unknown = [m for m in models if m not in GRID_MODELS]
    if unknown:
        parser.error(f"unknown models {unknown}; the grid has {list(GRID_MODELS)}")
    seeds = list(range(1 if args.smoke else args.seeds))
    given = all((args.runs, args.data, args.records_root, args.claims))
    tmp = Path(tempfile.mkdtemp(prefix="grid_smoke_")) if args.smoke and not given else None  # nothing lands in docs/
    runs_root = Path(args.runs or (tmp / "runs" if tmp else "runs/grid")).resolve()
    store = Cells(Path(args.data or (tmp / "cells" if tmp else DATA)).resolve())
    records_root = Path(args.records_root or (tmp / "records" if tmp else RECORDS)).resolve()
    claims_path = Path(args.claims or (tmp / "claims.md" if tmp else CLAIMS_PAGE)).resolve()
    units = plan_units(tasks, models, seeds) + ([Unit("diff_drive", "intervention", s) for s in seeds]
                                                 if args.interventions else [])
    pending = [u for u in units if missing_cells(u, store, args.smoke)]

    if args.profile:
        return _finish({"profile": profile(runs_root, tasks, models)}, started)
    if args.records:
        written = build_records(store, records_root, claims_path)
        return _finish({"records": len(written)}, started)
    probes: dict = {}
    costs = {u: expected_cost(u, store, runs_root, args.smoke, probes) for u in pending} if (args.plan or args.budget_hours) else {}
    if args.plan:
        print(f"{len(pending)} of {len(units)} units have missing cells")
        print(f"{'unit':32s} {'missing cells':>13s} {'expected':>10s}")
        for u in sorted(pending, key=lambda u: _known(costs[u])):
            print(f"{u.name:32s} {len(missing_cells(u, store, args.smoke)):13d} {_hours(costs[u]):>10s}")
        total = sum(_known(c) for c in costs.values())
        print(f"total expected: {_hours(total)} on one CPU" + (" and the unmeasured units" if any(
            math.isnan(c) for c in costs.values()) else ""))
        return _finish({"plan": {u.name: None if math.isnan(costs[u]) else round(costs[u], 1) for u in pending},
                        "expected_s": round(total, 1), "missing_units": len(pending)}, started)
    chosen = pending
    if args.budget_hours is not None:  # unmeasured units count as free: they run first and get measured
        chosen, spent = [], 0.0
        for u in sorted(pending, key=lambda u: _known(costs[u])):
            if spent + _known(costs[u]) <= args.budget_hours * 3600:
                chosen.append(u)
                spent += _known(costs[u])
        print(f"budget {args.budget_hours} h: {len(chosen)} of {len(pending)} units, expected {_hours(spent)}")
    results = run_units(chosen, runs_root, store, args)
    written = build_records(store, records_root, claims_path)
    done = sum(1 for u in units for _ in unit_cells(u, args.smoke)) - sum(len(missing_cells(u, store, args.smoke)) for u in units)
    missing = {u.name: len(missing_cells(u, store, args.smoke)) for u in units if missing_cells(u, store, args.smoke)}
    failed = [r for r in results if r.get("error")]
    summary = {"units_run": len(chosen), "failed": failed, "cells_done": done, "missing": missing,
               "records": len(written)}
    if args.smoke:
        check_smoke(store, tasks, models, records_root)
        summary["smoke"] = "ok"
    if failed:
        print(json.dumps(_finish(summary, started)))
        raise SystemExit(f"{len(failed)} units failed: {failed}")
    return _finish(summary, started)


def run_units(units: list[Unit], runs_root: Path, store: Cells, args) -> list[dict]:
    """Each unit as a Ray task (``recipes/sweep.py``'s runner), one CPU each."""
    if not units:
        return []
    import sweep

    saved = os.environ.get("PYTHONPATH")
    here = str(Path(__file__).resolve().parent)
    os.environ["PYTHONPATH"] = os.pathsep.join(filter(None, [here, saved]))  # Ray's workers import this script
    calls = [(run_unit, (u, str(runs_root), str(store.root), args.smoke)) for u in units]
    results = []
    try:
        for index, outcome in sweep.run_calls(calls, address=args.address, num_cpus=args.jobs):
            unit = units[index]
            results.append({"unit": unit.name, **outcome} if "error" in outcome else outcome["result"])
            print(f"[{len(results)}/{len(units)}] {unit.name}: {outcome.get('error', 'done')}", flush=True)
    finally:
        if saved is None:
            os.environ.pop("PYTHONPATH", None)
        else:
            os.environ["PYTHONPATH"] = saved
    return results


def check_smoke(store: Cells, tasks: list[str], models: list[str], records_root: Path) -> None:
    """Every task and model trained, every robustness condition written, and the records read back."""
    import records

    cells = store.all()
    trained = {(c["task"], c["model"]) for c in cells if c["cell"] == "train"}
    want = {(t, m) for t in tasks for m in models}
    if trained != want:
        raise SystemExit(f"smoke: training cells missing for {sorted(want - trained)}")
    bad = [c for c in cells if c["cell"] == "train" and not math.isfinite(c["score"])]
    bad += [c for c in cells if c["cell"] not in ("train", "intervention") and not all(map(math.isfinite, c["returns"]))]
    bad += [c for c in cells if c["cell"] == "intervention"
            and not all(math.isfinite(row[k]) for row in c["rows"] for k in ("mse_before", "mse_after", "mse_finetuned"))]
    if not any(c["cell"] == "intervention" for c in cells):
        raise SystemExit("smoke: no intervention cell")
    if bad:
        raise SystemExit(f"smoke: non-finite values in {[(c['task'], c['model'], c['cell']) for c in bad]}")
    loaded = records.load_records(records_root)
    if len(loaded) != len(records_from_cells(cells)):
        raise SystemExit(f"smoke: {len(loaded)} records read back, {len(records_from_cells(cells))} built")


def _known(seconds: float) -> float:
    return 0.0 if math.isnan(seconds) else seconds


def _hours(seconds: float) -> str:
    if math.isnan(seconds):
        return "unmeasured"
    return f"{seconds / 3600:.2f} h" if seconds >= 360 else f"{seconds / 60:.1f} min"


def _finish(summary: dict, started: float) -> dict:
    summary["seconds"] = round(time.perf_counter() - started, 1)
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
