"""Robustness of CADY against PETS: the paper's perturbation, fixed-graph, intervention and noise runs.

    python recipes/robustness.py experiment=perturbation   # (a) + (b): Cartpole (add Pusher below)
    python recipes/robustness.py experiment=perturbation "perturbation.tasks=[pusher]"
    python recipes/robustness.py experiment=intervention   # (c) wheeled robot, control gains
    python recipes/robustness.py experiment=navigation     # (d) wheeled robot, MPPI under noise
    python recipes/robustness.py experiment=navigation setting=reduced   # the tests' tiny run

(a) Episode returns (the env's true reward) under a frozen sensor (each state variable in turn,
from step floor(0.1 max_steps)) and under observation noise N(0, 0.05), against nominal episodes
with the same seeds: PD = (x - x_ref) / |x_ref|. (b) The same for CADY's f^D with its most likely
graph as a fixed mask. Models come from ``cady_mbrl.train``. (c) One-step MSE of the predictive
mean before a ControlGain intervention, after it, and after fine-tuning on the recent trajectory,
scored on later held-out steps. (d) Success, time and distance of MPPI on a mission under
observation noise. Every cell is one JSON file under ``out_dir``; a rerun skips finished cells.
Each experiment ends with a CSV, a markdown table and a PNG in ``report_dir``.
"""
from __future__ import annotations

import copy
import math
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from tqdm.auto import tqdm

import utils_cady_mbrl as U
import utils_robustness as R
import torchrl_cady.envs as envs
from torchrl_cady.planners import MPPIPlanner


# --- (a) + (b): frozen sensor and observation noise --------------------------------------------
def perturbation_cells(cfg: DictConfig, device: torch.device) -> list[dict]:
    p, out = cfg.perturbation, Path(cfg.out_dir)
    store, rows = R.CellStore(out / "perturbation" / "cells"), []
    for task_name in p.tasks:
        trained = {}
        for name in dict.fromkeys(m.removesuffix("_fixed") for m in p.models):
            run_dir = R.train_with_recipe(task_name, p.train[task_name][name], out / "train" / f"{task_name}_{name}", device)
            trained[name] = R.load_trained(run_dir, device)
        train_cfg, task, _ = next(iter(trained.values()))
        max_steps = train_cfg.task.max_steps
        names = task.state_names
        index = task.modelled_index if task.modelled_index is not None else range(task.observation_dim)
        variables = list(p.frozen_variables) if p.frozen_variables is not None else list(range(len(names)))
        conditions = {"nominal": p.nominal_reps, **{f"frozen_{index[v]}": p.frozen_reps for v in variables}, "noise": p.noise_reps}
        fixed_conditions = p.fixed_conditions if p.fixed_conditions is not None else list(conditions)
        cells = [(m, c, r) for m in p.models for c, reps in conditions.items() for r in range(reps)
                 if not (m.endswith("_fixed") and c not in fixed_conditions)]
        for model_name, condition, rep in tqdm(cells, desc=f"{task_name} episodes", disable=not cfg.progress):
            base = model_name.removesuffix("_fixed")
            run_cfg, task, f_d = trained[base]
            seed = cfg.seed * 1000 + 100 + rep  # the same seeds for every model and condition

            def episode():
                model = f_d
                if model_name.endswith("_fixed"):  # the paper's ablation: f^D with its most likely graph
                    model = copy.deepcopy(f_d)
                    model.mask_mode = "most_likely"
                env = task.make_env(device=run_cfg.device, seed=seed)
                planner = R.make_eval_planner(run_cfg, model, task, env.action_spec, p.planner.get(base))
                transform = R.perturbation(condition, max_steps=max_steps, fraction=p.frozen_fraction,
                                           variance=p.noise_variance, seed=seed)
                t0 = time.perf_counter()
                rollout = R.run_episode(R.with_transforms(env, transform, planner.make_tensordict_primer()), planner, max_steps, seed)
                return {"return": rollout["next", "reward"].sum().item(), "steps": rollout.numel(),
                        "wall_s": time.perf_counter() - t0}

            row = store.run(dict(task=task_name, model=model_name, condition=condition, rep=rep), episode)
            row["variable"] = names[list(index).index(int(condition.split("_")[1]))] if condition.startswith("frozen_") else ""
            rows.append(row)
    return rows


def perturbation_report(rows: list[dict], cfg: DictConfig) -> dict:
    models = list(cfg.perturbation.models)
    summary, table, ablation = [], [], []
    for task_name in dict.fromkeys(r["task"] for r in rows):
        task_rows = [r for r in rows if r["task"] == task_name]
        conditions = list(dict.fromkeys(r["condition"] for r in task_rows))
        stats = {}
        for m in models:
            ref = R.mean(r["return"] for r in task_rows if r["model"] == m and r["condition"] == "nominal")
            for c in conditions + ["frozen_mean"]:  # a condition a model skipped reads nan
                stats[m, c] = dict(task=task_name, model=m, condition=c, n=0, return_mean=float("nan"),
                                   return_std=float("nan"), pd=float("nan"))
            for c in (c for c in conditions if any(r["model"] == m and r["condition"] == c for r in task_rows)):
                returns = [r["return"] for r in task_rows if r["model"] == m and r["condition"] == c]
                x = R.mean(returns)
                stats[m, c] = dict(task=task_name, model=m, condition=c, n=len(returns), return_mean=x,
                                   return_std=R.std(returns), pd=(x - ref) / abs(ref))
            frozen = [stats[m, c]["pd"] for c in conditions if c.startswith("frozen_") and stats[m, c]["n"]]
            if frozen:
                stats[m, "frozen_mean"].update(n=len(frozen), pd=R.mean(frozen))
        label = {r["condition"]: f"frozen {r['variable']}" for r in task_rows if r["variable"]}
        label.update(nominal="nominal", noise=f"noise var {cfg.perturbation.noise_variance}", frozen_mean="frozen, mean PD")
        for c in [*conditions, "frozen_mean"]:
            summary += [stats[m, c] for m in models]
            line = {"task": task_name, "condition": label[c]}
            for m in models:
                s = stats[m, c]
                if not s["n"]:
                    line[m] = "not run"
                elif c == "frozen_mean":
                    line[m] = f"{s['pd']:+.1%}"
                else:  # one episode has no spread to show
                    spread = f" ± {s['return_std']:.1f}" if s["n"] > 1 else ""
                    line[m] = f"{s['return_mean']:.1f}{spread} ({s['pd']:+.1%})"
            table.append(line)
            if "cady" in models and "cady_fixed" in models and c != "frozen_mean" and stats["cady_fixed", c]["n"]:
                dist, fixed = stats["cady", c]["return_mean"], stats["cady_fixed", c]["return_mean"]
                ablation.append({"task": task_name, "condition": label[c], "cady (distribution)": f"{dist:.1f}",
                                 "cady_fixed (most likely graph)": f"{fixed:.1f}",
                                 "fixed vs distribution": f"{(fixed - dist) / abs(dist):+.1%}"})
        if "cady" in models and "cady_fixed" in models:  # every episode both ran, pooled
            both = [c for c in conditions if stats["cady_fixed", c]["n"]]
            pooled = {m: R.mean(r["return"] for r in task_rows if r["model"] == m and r["condition"] in both)
                      for m in ("cady", "cady_fixed")}
            ablation.append({"task": task_name, "condition": "all of the above, pooled",
                             "cady (distribution)": f"{pooled['cady']:.1f}", "cady_fixed (most likely graph)": f"{pooled['cady_fixed']:.1f}",
                             "fixed vs distribution": f"{(pooled['cady_fixed'] - pooled['cady']) / abs(pooled['cady']):+.1%}"})
    p = cfg.perturbation
    report = Path(cfg.report_dir)
    stem = "perturbation_" + "_".join(p.tasks)
    note = (f"Mean ± std of the episode return (env reward) over episodes (no std for one episode); in brackets "
            f"PD = (x - x_ref) / |x_ref| "
            f"against the same model's nominal mean. Reps: nominal {p.nominal_reps}, frozen {p.frozen_reps} per "
            f"variable, noise {p.noise_reps}.")
    R.write_report(table, ["task", "condition", *models], report / stem, "(a) Degradation under perturbations", note)
    R.write_report(summary, ["task", "model", "condition", "n", "return_mean", "return_std", "pd"], report / f"{stem}_long",
                   "(a) Per model and condition")
    if ablation:
        R.write_report(ablation, list(ablation[0]), report / stem.replace("perturbation", "fixed_graph"),
                       "(b) Fixed most likely graph vs the distribution",
                       "Relative change of the mean return, same seeds and perturbations.")
    plt = R.pyplot()
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    fig, axes = plt.subplots(1, len(tasks), figsize=(6 * len(tasks), 3.6), squeeze=False)
    for ax, task_name in zip(axes[0], tasks):
        conds = [s["condition"] for s in summary if s["task"] == task_name and s["model"] == models[0] and s["condition"] != "nominal"]
        series = {m: [100 * stats_pd(summary, task_name, m, c) for c in conds] for m in models}
        labels = {r["condition"]: f"frozen {r['variable']}" for r in rows if r["variable"]}
        R.grouped_bars(ax, [labels.get(c, c.replace("_", " ")) for c in conds], series)
        ax.set_ylabel("PD of the return [%]")
        ax.set_title(f"{task_name}: degradation vs nominal")
    fig.tight_layout()
    fig.savefig(report / f"{stem}.png", dpi=120)
    plt.close(fig)
    return {"rows": summary, "table": table, "ablation": ablation}


def stats_pd(summary: list[dict], task: str, model: str, condition: str) -> float:
    return next(s["pd"] for s in summary if (s["task"], s["model"], s["condition"]) == (task, model, condition))


# --- (c): control-gain interventions on the wheeled robot --------------------------------------
def intervention_cells(cfg: DictConfig, device: torch.device) -> list[dict]:
    c, d = cfg.intervention, cfg.diff_drive
    models = R.diff_drive_models(cfg, c.models, device)
    store, rows = R.CellStore(Path(cfg.out_dir) / "intervention" / "cells"), []
    total, k0 = c.nominal_steps + c.intervention_steps, c.nominal_steps
    k1 = k0 + c.finetune_steps
    cells = [(tuple(g), s, m) for g in c.gains for s in range(c.seeds) for m in c.models]
    episodes = {}
    for gains, s, kind in tqdm(cells, desc="intervention cells", disable=not cfg.progress):
        seed = cfg.seed * 1000 + 500 + s  # never a training seed; the same episode for every model

        def cell():
            if (gains, s) not in episodes:
                mission = R.random_mission(seed, max_steps=total, **d.mission)
                env = R.with_transforms(R.diff_drive_env(mission), envs.ControlGain(list(gains), start_step=k0))
                episodes[gains, s] = R.drive(env, R.PurePursuit(**d.controller, seed=seed), total, seed)
            ep = episodes[gains, s]
            if ep.numel() != total:
                raise RuntimeError(f"the intervention episode ended after {ep.numel()} of {total} steps: add waypoints")
            torch.manual_seed(seed)
            model = models[kind]
            tuned = R.finetuned(model, ep[k0:k1], c.finetune, seed)
            mse = lambda m, part: R.one_step_mse(m, part, c.mean_samples)  # noqa: E731
            return {"mse_before": mse(model, ep[:k0]), "mse_after_recent": mse(model, ep[k0:k1]),
                    "mse_after": mse(model, ep[k1:]), "mse_finetuned": mse(tuned, ep[k1:])}

        rows.append(store.run(dict(gains=f"{gains[0]}x{gains[1]}", seed=s, model=kind), cell))
    return rows


def intervention_report(rows: list[dict], cfg: DictConfig) -> dict:
    c = cfg.intervention
    metrics = ["mse_before", "mse_after_recent", "mse_after", "mse_finetuned"]
    summary = []
    for gains in dict.fromkeys(r["gains"] for r in rows):
        for m in c.models:
            cell = [r for r in rows if r["gains"] == gains and r["model"] == m]
            line = {"gains (v x omega)": gains, "model": m, "seeds": len(cell)}
            line.update({k: R.mean(r[k] for r in cell) for k in metrics})
            line["finetuned / before"] = line["mse_finetuned"] / line["mse_before"]
            summary.append(line)
    k0, k1, total = c.nominal_steps, c.nominal_steps + c.finetune_steps, c.nominal_steps + c.intervention_steps
    note = (f"One-step MSE (raw units, mean over x, y, theta) of the predictive mean. before: steps [0, {k0}) (nominal, "
            f"unseen in training); after_recent: [{k0}, {k1}) under the gains, before fine-tuning (the fine-tuning data); "
            f"after: [{k1}, {total}) before fine-tuning; finetuned: [{k1}, {total}) after fine-tuning on [{k0}, {k1}). "
            f"Mean over {c.seeds} seeds.")
    R.write_report(summary, list(summary[0]), Path(cfg.report_dir) / "intervention", "(c) Control-gain interventions", note)
    plt = R.pyplot()
    schedules = list(dict.fromkeys(r["gains"] for r in rows))
    fig, axes = plt.subplots(1, len(schedules), figsize=(3.4 * len(schedules), 3.4), squeeze=False, sharey=True)
    for ax, gains in zip(axes[0], schedules):
        series = {k.removeprefix("mse_"): [next(s[k] for s in summary if (s["gains (v x omega)"], s["model"]) == (gains, m))
                                           for m in c.models] for k in metrics}
        R.grouped_bars(ax, list(c.models), series)
        ax.set_yscale("log")
        ax.set_title(f"gains v x omega = {gains}", fontsize=9)
    axes[0][0].set_ylabel("one-step MSE")
    fig.tight_layout()
    fig.savefig(Path(cfg.report_dir) / "intervention.png", dpi=120)
    plt.close(fig)
    return {"rows": summary}


# --- (d): navigation under observation noise ---------------------------------------------------
def navigation_cells(cfg: DictConfig, device: torch.device) -> list[dict]:
    n = cfg.navigation
    models = R.diff_drive_models(cfg, n.models, device)
    mission = envs.MISSIONS[n.mission]
    max_steps = n.max_steps or mission.max_steps
    store, rows = R.CellStore(Path(cfg.out_dir) / "navigation" / "cells"), []
    cells = [(v, r, m) for v in n.noise_variances for r in range(n.reps) for m in n.models]
    for variance, rep, kind in tqdm(cells, desc="navigation episodes", disable=not cfg.progress):
        seed = cfg.seed * 1000 + 700 + rep

        def episode():
            objective = envs.DiffDriveObjective(mission)
            env = R.diff_drive_env(n.mission)
            planner = MPPIPlanner(models[kind], objective, objective.termination, env.action_spec, **n.planner)
            noisy = R.with_transforms(env, envs.ObservationNoise(variance=variance, seed=seed), planner.make_tensordict_primer())
            t0 = time.perf_counter()
            rollout = R.run_episode(noisy, R.SyncedPlanner(planner, objective), max_steps, seed)
            success = bool(rollout["next", "success"][-1])
            return {"success": success, "steps": rollout.numel(),
                    "time_s": rollout.numel() * envs.diff_drive.DIFF_DRIVE_DT if success else float("nan"),
                    "distance_m": rollout["next", "distance_travelled"][-1].item(),
                    "waypoints_reached": int(rollout["next", "waypoint_index"][-1]),
                    "wall_s": time.perf_counter() - t0, "path": env._env.unwrapped.trajectory.round(3).tolist()}

        rows.append(store.run(dict(variance=variance, rep=rep, model=kind), episode))
    return rows


def navigation_report(rows: list[dict], cfg: DictConfig) -> dict:
    n = cfg.navigation
    summary = []
    for variance in n.noise_variances:
        for m in n.models:
            cell = [r for r in rows if r["variance"] == variance and r["model"] == m]
            summary.append({"noise variance": variance, "model": m, "episodes": len(cell),
                            "success rate": R.mean(float(r["success"]) for r in cell),
                            "time [s] (successes)": R.mean(r["time_s"] for r in cell),
                            "distance [m]": R.mean(r["distance_m"] for r in cell),
                            "waypoints reached": R.mean(r["waypoints_reached"] for r in cell)})
    mission = envs.MISSIONS[n.mission]
    note = (f"MPPI ({n.planner.propagation} propagation) on {n.mission} ({len(mission.waypoints)} waypoints, limit "
            f"{n.max_steps or mission.max_steps} steps of "
            f"{envs.diff_drive.DIFF_DRIVE_DT} s), Gaussian observation noise of the given variance on x, y, theta; "
            f"{n.reps} episodes per cell. Time is averaged over successful episodes only.")
    R.write_report(summary, list(summary[0]), Path(cfg.report_dir) / "navigation", "(d) Navigation under observation noise", note)
    plt = R.pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.4))
    x = [max(v, 1e-3) for v in n.noise_variances]  # variance 0 drawn at 1e-3 on the log axis
    for m in n.models:
        lines = [s for s in summary if s["model"] == m]
        for ax, key in zip(axes, ["success rate", "time [s] (successes)", "distance [m]"]):
            ax.plot(x, [s[key] for s in lines], marker="o", label=m)
            ax.set_xscale("log")
            ax.set_xlabel("observation noise variance (0 at 1e-3)")
            ax.set_ylabel(key)
            ax.grid(alpha=0.3)
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(Path(cfg.report_dir) / "navigation.png", dpi=120)
    plt.close(fig)
    # the true paths of the first episode of every cell
    fig, axes = plt.subplots(len(n.models), len(n.noise_variances), figsize=(2.2 * len(n.noise_variances), 2.3 * len(n.models)),
                             squeeze=False)
    waypoints = torch.tensor(mission.waypoints)
    for i, m in enumerate(n.models):
        for j, variance in enumerate(n.noise_variances):
            ax = axes[i][j]
            ax.plot(waypoints[:, 0], waypoints[:, 1], "o", color="tab:orange", ms=4)
            for r in (r for r in rows if r["model"] == m and r["variance"] == variance):
                path = torch.tensor(r["path"])
                ax.plot(path[:, 0], path[:, 1], lw=0.8, color="tab:green" if r["success"] else "tab:red")
            ax.set_title(f"{m}, var {variance}", fontsize=8)
            ax.set_aspect("equal", adjustable="datalim")
    fig.tight_layout()
    fig.savefig(Path(cfg.report_dir) / "navigation_paths.png", dpi=110)
    plt.close(fig)
    return {"rows": summary}


EXPERIMENTS = {
    "perturbation": (perturbation_cells, perturbation_report),
    "intervention": (intervention_cells, intervention_report),
    "navigation": (navigation_cells, navigation_report),
}


def run(cfg: DictConfig) -> dict:
    """Run (or resume) one experiment and write its report; returns the cells and the summary."""
    if cfg.setting not in ("full", "reduced"):
        raise ValueError(f"setting must be full or reduced, got {cfg.setting!r}")
    if cfg.setting == "reduced":
        cfg = OmegaConf.merge(cfg, cfg.reduced)
    if cfg.experiment not in EXPERIMENTS:
        raise ValueError(f"unknown experiment {cfg.experiment!r}; choose from {sorted(EXPERIMENTS)}")
    torch.set_num_threads(cfg.threads)
    device = R.pick_device(cfg.device)
    cells, report = EXPERIMENTS[cfg.experiment]
    start = time.perf_counter()
    rows = cells(cfg, device)
    summary = report(rows, cfg)
    seconds = time.perf_counter() - start
    name = cfg.experiment if cfg.experiment != "perturbation" else "perturbation_" + "_".join(cfg.perturbation.tasks)
    print((Path(cfg.report_dir) / f"{name}.md").read_text())
    print(f"{cfg.experiment} ({cfg.setting}, {device}): {len(rows)} cells, {seconds:.0f} s in this call; report in {cfg.report_dir}")
    return {"cells": rows, "summary": summary, "seconds": seconds, "device": str(device)}


@hydra.main(config_path="config", config_name="robustness", version_base=None)
def main(cfg: DictConfig) -> None:
    run(cfg)


if __name__ == "__main__":
    main()
