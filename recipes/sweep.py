"""A grid of cady_mbrl runs (config overrides x seeds) as Ray tasks, aggregated into one CSV and a plot.

    python recipes/sweep.py                                        # CADY vs PETS on Cartpole, 3 seeds
    python recipes/sweep.py 'seeds=[0,1]' '+grid.fit.epochs=[8,16]' 'overrides=["trials=5"]'  # 4 configs
    python recipes/sweep.py '~grid.model' '+grid.planner.name=[cem,mppi]'  # replace an axis
    python recipes/sweep.py ray.address=auto                       # on a running cluster (docs/sweeps.md)

Each run is ``cady_mbrl.train`` in its own folder ``sweep_dir/<config>/seed<k>`` and writes only
there. A run that finished leaves ``done.json`` and is skipped when the sweep is started again;
a run that raises is retried by Ray (``max_retries``), resuming from its last checkpoint, then
reported failed with its error. The sweep writes ``metrics.csv`` (every trial of every finished
run), ``returns.png`` (return vs trial, mean and spread over seeds) and ``sweep.json`` (counts of
completed, skipped and failed runs, with the errors) into ``sweep_dir``.
"""
from __future__ import annotations

import os

# Read by Ray when it is imported (cady_mbrl imports it too): the local Ray stays on 127.0.0.1 (ray_loopback.py).
os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")

import itertools  # noqa: E402
import json  # noqa: E402
import re  # noqa: E402
import socket  # noqa: E402
import time  # noqa: E402
import traceback  # noqa: E402
import uuid  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import hydra  # noqa: E402
import numpy as np  # noqa: E402
import ray  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402

import cady_mbrl  # noqa: E402
import config_schema  # noqa: E402
import utils_cady_mbrl as U  # noqa: E402
from ray_loopback import ray_session  # noqa: E402
from run_folder import flatten  # noqa: E402


# --- the grid ----------------------------------------------------------------------------------
@dataclass
class Run:
    config_name: str  # slug of the grid point, e.g. "model-pets"
    seed: int
    config: dict  # the composed recipe config, resolved; run_dir is sweep_dir/<config_name>/seed<seed>

    @property
    def name(self) -> str:
        return f"{self.config_name}/seed{self.seed}"

    @property
    def run_dir(self) -> Path:
        return Path(self.config["run_dir"])


def grid_points(grid: dict) -> list[list[str]]:
    """The product of the grid's axes as Hydra overrides; nested keys are dotted ones.

    >>> grid_points({"model": ["cady", "pets"], "fit": {"epochs": [8]}})
    [['model=cady', 'fit.epochs=8'], ['model=pets', 'fit.epochs=8']]
    """
    def as_override(value):
        return "null" if value is None else str(value).lower() if isinstance(value, bool) else str(value)

    named = {key: value if isinstance(value, list) else [value] for key, value in flatten(grid).items()}
    return [[f"{k}={as_override(v)}" for k, v in zip(named, values)] for values in itertools.product(*named.values())]


def slug(overrides: list[str]) -> str:
    """A folder name for a grid point: ``['model=pets', 'fit.epochs=8']`` -> ``model-pets_fit.epochs-8``."""
    return re.sub(r"[^\w.\-]", "-", "_".join(o.replace("=", "-") for o in overrides)) or "default"


def plan_runs(cfg: DictConfig) -> list[Run]:
    """Every run of the sweep: ``overrides``, then one grid point, then ``seed=<k>``, on ``recipe``.
    Progress bars are off: those of parallel runs would interleave in the driver's output."""
    sweep_dir = Path(cfg.sweep_dir).resolve()  # absolute: Ray workers do not share the driver's cwd
    runs = []
    for point in grid_points(OmegaConf.to_container(cfg.grid, resolve=True)):
        for seed in cfg.seeds:
            recipe = U.compose_recipe(cfg.recipe, ["progress=false", *cfg.overrides, *point, f"seed={seed}"])
            recipe.run_dir = str(sweep_dir / slug(point) / f"seed{seed}")
            runs.append(Run(slug(point), int(seed), OmegaConf.to_container(recipe, resolve=True)))
    if len({r.name for r in runs}) < len(runs):
        raise ValueError(f"two grid points share a folder name: {[r.name for r in runs]}")
    return runs


def check_same_settings(run: Run) -> None:
    """A run folder already holding a run with other settings is an error, not something to resume or skip."""
    path = run.run_dir / "config.yaml"
    if not path.exists():
        return
    # an older run's config.yaml lacks the keys added since: the schema fills in what it ran with
    before = flatten(OmegaConf.to_container(config_schema.recipe_config(OmegaConf.load(path))))
    now = flatten(run.config)
    differ = sorted(k for k in before.keys() | now.keys() if k != "resume" and before.get(k) != now.get(k))
    if differ:
        raise ValueError(f"{run.run_dir} holds a run with other settings ({', '.join(differ[:5])}): "
                         "choose another sweep_dir, or remove that folder to start it again")


# --- one run: the body of a Ray task -----------------------------------------------------------
def execute_run(config: dict, sweep_id: str, fail_on_purpose: bool = False) -> dict:
    """Train one run in its own folder, logging each attempt to ``attempts.json`` there; a run that
    finishes writes ``done.json`` last (atomically), so a folder holding it is a complete run."""
    run_dir = Path(config["run_dir"])
    run_dir.mkdir(parents=True, exist_ok=True)
    log_path = run_dir / "attempts.json"
    attempts = json.loads(log_path.read_text()) if log_path.exists() else []
    attempt = {"sweep": sweep_id, "attempt": 1 + sum(a["sweep"] == sweep_id for a in attempts),
               "host": socket.gethostname(), "pid": os.getpid(), "started": time.time(), "error": None}
    attempts.append(attempt)
    U.atomic_write_text(json.dumps(attempts, indent=1), log_path)

    cfg = OmegaConf.create(config)
    cfg.resume = (run_dir / "checkpoint.pt").exists()  # a retried or interrupted run goes on from its last trial
    started = time.perf_counter()
    try:
        if fail_on_purpose:
            raise RuntimeError(f"{run_dir} fails on purpose (fail_on_purpose)")
        results = cady_mbrl.train(cfg)
    except Exception as err:
        attempt.update(error=f"{type(err).__name__}: {err}", traceback=traceback.format_exc())
        U.atomic_write_text(json.dumps(attempts, indent=1), log_path)
        raise  # Ray retries it (max_retries) or hands it to the driver
    done = {"trials": len(results["rows"]), "final_return": results["returns"][-1],
            "wall_s": time.perf_counter() - started, "attempt": attempt["attempt"], "finished": time.time()}
    U.atomic_write_text(json.dumps(done, indent=1), run_dir / "done.json")
    return done


def attempts_in(run: Run, sweep_id: str) -> int:
    path = run.run_dir / "attempts.json"
    return sum(a["sweep"] == sweep_id for a in json.loads(path.read_text())) if path.exists() else 0


def _error_text(err: Exception) -> str:
    cause = getattr(err, "cause", None) or err  # a RayTaskError carries the run's own exception
    return f"{type(cause).__name__}: {cause}"


# --- Ray tasks ---------------------------------------------------------------------------------
def run_calls(calls, *, address: str | None = None, num_cpus: int | None = None, cpus_per_call: int = 1,
              max_retries: int = 1, object_store_mb: int = 100, worker_niceness: int = 0):
    """Run ``fn(*args)`` for each ``(fn, args)`` of ``calls`` as a Ray task (:func:`ray_session`:
    a local Ray bound to 127.0.0.1 when ``address`` is None), ``cpus_per_call`` CPUs each; a call
    that raises is retried ``max_retries`` times. Yields ``(index, outcome)`` as each call ends,
    ``outcome`` being ``{"result": value}`` or ``{"error": "Type: message"}``. Nothing starts Ray
    when ``calls`` is empty."""
    if not calls:
        return
    with ray_session(address, num_cpus=num_cpus, object_store_mb=object_store_mb, worker_niceness=worker_niceness):
        refs = {}
        for index, (fn, args) in enumerate(calls):
            task = ray.remote(fn).options(num_cpus=cpus_per_call, max_retries=max_retries, retry_exceptions=True)
            refs[task.remote(*args)] = index
        waiting = list(refs)
        while waiting:
            (ref,), waiting = ray.wait(waiting, num_returns=1)
            try:
                outcome = {"result": ray.get(ref)}
            except ray.exceptions.RayError as err:
                outcome = {"error": _error_text(err)}
            yield refs[ref], outcome


# --- the sweep ---------------------------------------------------------------------------------
def run_sweep(cfg: DictConfig) -> dict:
    """Run every run of the grid that has no ``done.json`` yet, as Ray tasks, then aggregate all of them."""
    started = time.perf_counter()
    runs = plan_runs(cfg)
    sweep_dir = Path(cfg.sweep_dir).resolve()
    chosen = cfg.fail_on_purpose
    if chosen is not None and not any(chosen in (r.name, r.config_name) for r in runs):
        raise ValueError(f"fail_on_purpose={chosen!r} names no run of {[r.name for r in runs]}")
    for run in runs:
        check_same_settings(run)
    outcome = {r.name: {"status": "skipped", "attempts": 0} for r in runs if (r.run_dir / "done.json").exists()}
    pending = [r for r in runs if r.name not in outcome]
    print(f"sweep {sweep_dir}: {len(runs)} runs, {len(outcome)} already done, {len(pending)} to run")
    sweep_id = uuid.uuid4().hex[:12]
    calls = [(execute_run, (r.config, sweep_id, chosen in (r.name, r.config_name))) for r in pending]
    done = 0
    for index, result in run_calls(calls, address=cfg.ray.address, num_cpus=cfg.ray.num_cpus,
                                   cpus_per_call=cfg.ray.cpus_per_run, max_retries=cfg.max_retries,
                                   object_store_mb=cfg.ray.object_store_mb, worker_niceness=cfg.ray.worker_niceness):
        run, done = pending[index], done + 1
        if "error" in result:
            outcome[run.name] = {"status": "failed", "error": result["error"]}
        else:
            outcome[run.name] = {"status": "completed", "wall_s": result["result"]["wall_s"]}
        outcome[run.name]["attempts"] = attempts_in(run, sweep_id)
        print(f"[{done}/{len(pending)}] {run.name}: {outcome[run.name]['status']}"
              + (f" ({outcome[run.name]['error']})" if "error" in outcome[run.name] else ""))
    return aggregate(cfg, runs, outcome, sweep_dir, wall_s=time.perf_counter() - started)


def aggregate(cfg: DictConfig, runs: list[Run], outcome: dict, sweep_dir: Path, wall_s: float) -> dict:
    """``metrics.csv`` / ``metrics.json`` (one row per trial of each finished run, with its config and
    seed), ``returns.png`` and ``sweep.json`` in ``sweep_dir``; returns the summary."""
    rows = [{"config": r.config_name, "seed": r.seed, **row} for r in runs if outcome[r.name]["status"] != "failed"
            for row in json.loads((r.run_dir / "metrics.json").read_text())]
    sweep_dir.mkdir(parents=True, exist_ok=True)
    U.write_metrics(rows, sweep_dir)
    curves = {}  # config -> trial -> returns over seeds
    for row in rows:
        curves.setdefault(row["config"], {}).setdefault(row["trial"], []).append(row["train/return"])
    plot_returns(curves, sweep_dir / "returns.png", f"{cfg.recipe}: return over seeds")
    statuses = [o["status"] for o in outcome.values()]
    summary = {
        "sweep_dir": str(sweep_dir), "recipe": cfg.recipe, "runs": len(runs),
        **{s: statuses.count(s) for s in ("completed", "skipped", "failed")},
        "configs": sorted({r.config_name for r in runs}), "seeds": sorted({r.seed for r in runs}),
        "final_return": {c: _spread(by_trial[max(by_trial)]) for c, by_trial in curves.items()},
        "failures": [{"run": name, "error": o["error"], "attempts": o["attempts"]}
                     for name, o in outcome.items() if o["status"] == "failed"],
        "outcome": outcome, "wall_s": wall_s,
        "files": {k: str(sweep_dir / f) for k, f in (("csv", "metrics.csv"), ("plot", "returns.png"))},
    }
    U.atomic_write_text(json.dumps(summary, indent=1), sweep_dir / "sweep.json")
    return summary


def _spread(values: list[float]) -> dict:
    v = np.asarray(values, dtype=float)
    return {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if v.size > 1 else 0.0, "seeds": int(v.size)}


def plot_returns(curves: dict, path: Path, title: str) -> None:
    import matplotlib.ticker

    fig, ax = U.pyplot().subplots(figsize=(5.5, 3.5))
    for config, by_trial in sorted(curves.items()):
        trials = sorted(by_trial)
        stats = [_spread(by_trial[t]) for t in trials]
        mean, std = np.array([s["mean"] for s in stats]), np.array([s["std"] for s in stats])
        line, = ax.plot(trials, mean, marker="o", label=f"{config} ({max(s['seeds'] for s in stats)} seeds)")
        ax.fill_between(trials, mean - std, mean + std, color=line.get_color(), alpha=0.2)
    ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    ax.set_xlabel("trial (0 = random actions)")
    ax.set_ylabel("episode return (mean ± std)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    if curves:
        ax.legend(fontsize=8)
    U.save_figure(fig, path)


@hydra.main(config_path="config", config_name="sweep", version_base=None)
def main(cfg: DictConfig) -> None:
    summary = run_sweep(cfg)
    print(f"{summary['runs']} runs: {summary['completed']} completed, {summary['skipped']} skipped, "
          f"{summary['failed']} failed, in {summary['wall_s']:.1f} s")
    for failure in summary["failures"]:
        print(f"  failed: {failure['run']} after {failure['attempts']} attempts: {failure['error']}")
    for config, s in summary["final_return"].items():
        print(f"  {config}: final return {s['mean']:.1f} ± {s['std']:.1f} over {s['seeds']} seeds")
    print(f"sweep folder: {summary['sweep_dir']} (metrics.csv, returns.png, sweep.json)")


if __name__ == "__main__":
    main()
