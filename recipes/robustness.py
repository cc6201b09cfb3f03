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
Each experiment ends with a CSV, a markdown table and a PNG in ``report_dir``
(``robustness_reports.py``).
"""
from __future__ import annotations

import copy
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from tqdm.auto import tqdm

import robustness_reports as reports
import utils_robustness as R
import torchrl_cady.envs as envs
from diff_drive_tools import PurePursuit
from torchrl_cady.envs import diff_drive
from torchrl_cady.planners import MPPIPlanner


# --- (a) + (b): frozen sensor and observation noise --------------------------------------------
def perturbation_cells(cfg: DictConfig, device: torch.device) -> list[dict]:
    p, out = cfg.perturbation, Path(cfg.out_dir)
    store, rows = R.CellStore(out / "perturbation" / "cells"), []
    for task_name in p.tasks:
        trained = {}
        for name in dict.fromkeys(m.removesuffix("_fixed") for m in p.models):
            run_dir = R.train_with_recipe(task_name, p.train[task_name][name], out / "train" / f"{task_name}_{name}",
                                          device)
            trained[name] = R.load_trained(run_dir, device)
        train_cfg, task, _ = next(iter(trained.values()))
        max_steps = train_cfg.task.max_steps
        names = task.state_names
        index = task.modelled_index if task.modelled_index is not None else range(task.observation_dim)
        variables = list(p.frozen_variables) if p.frozen_variables is not None else list(range(len(names)))
        conditions = {"nominal": p.nominal_reps, **{f"frozen_{index[v]}": p.frozen_reps for v in variables},
                      "noise": p.noise_reps}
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
                env = R.with_transforms(env, transform, planner.make_tensordict_primer())
                rollout = R.run_episode(env, planner, max_steps, seed)
                return {"return": rollout["next", "reward"].sum().item(), "steps": rollout.numel(),
                        "wall_s": time.perf_counter() - t0}

            row = store.run(dict(task=task_name, model=model_name, condition=condition, rep=rep), episode)
            frozen = condition.startswith("frozen_")
            row["variable"] = names[list(index).index(int(condition.split("_")[1]))] if frozen else ""
            rows.append(row)
    return rows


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
                mission = diff_drive.random_mission(seed, max_steps=total, **d.mission)
                env = R.with_transforms(diff_drive.make_mission_env(mission),
                                        envs.ControlGain(list(gains), start_step=k0))
                episodes[gains, s] = R.run_episode(env, PurePursuit(**d.controller, seed=seed), total, seed)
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


# --- (d): navigation under observation noise ---------------------------------------------------
def navigation_cells(cfg: DictConfig, device: torch.device) -> list[dict]:
    n = cfg.navigation
    # The observation carries the active waypoint, which the models pass through; noise is on x, y, theta only.
    task = envs.diff_drive_mission_task(n.mission)
    fitted = R.diff_drive_models(cfg, [m for m in n.models if m != "truth"], device)
    models = {"truth": diff_drive.DiffDriveKinematics(observe_target=True),
              **{kind: task.wrap_model(model).to(device) for kind, model in fitted.items()}}
    max_steps = n.max_steps or diff_drive.MISSIONS[n.mission].max_steps
    store, rows = R.CellStore(Path(cfg.out_dir) / "navigation" / "cells"), []
    cells = [(v, r, m) for v in n.noise_variances for r in range(n.reps) for m in n.models]
    for variance, rep, kind in tqdm(cells, desc="navigation episodes", disable=not cfg.progress):
        seed = cfg.seed * 1000 + 700 + rep

        def episode():
            env = task.make_env()
            planner = MPPIPlanner(models[kind], task.reward_fn, task.termination_fn, env.action_spec, **n.planner)
            noise = [variance if name in task.state_names else 0.0 for name in task.all_observation_names]
            noisy = R.with_transforms(env, envs.ObservationNoise(variance=noise, seed=seed),
                                      planner.make_tensordict_primer())
            t0 = time.perf_counter()
            rollout = R.run_episode(noisy, planner, max_steps, seed)
            success = bool(rollout["next", "success"][-1])
            return {"success": success, "steps": rollout.numel(),
                    "time_s": rollout.numel() * diff_drive.DIFF_DRIVE_DT if success else float("nan"),
                    "distance_m": rollout["next", "distance_travelled"][-1].item(),
                    "waypoints_reached": int(rollout["next", "waypoint_index"][-1]),
                    "wall_s": time.perf_counter() - t0, "path": env._env.unwrapped.trajectory.round(3).tolist()}

        rows.append(store.run(dict(variance=variance, rep=rep, model=kind), episode))
    return rows


EXPERIMENTS = {
    "perturbation": (perturbation_cells, reports.perturbation_report),
    "intervention": (intervention_cells, reports.intervention_report),
    "navigation": (navigation_cells, reports.navigation_report),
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
    print(f"{cfg.experiment} ({cfg.setting}, {device}): {len(rows)} cells, {seconds:.0f} s in this call; "
          f"report in {cfg.report_dir}")
    return {"cells": rows, "summary": summary, "seconds": seconds, "device": str(device)}


@hydra.main(config_path="config", config_name="robustness", version_base=None)
def main(cfg: DictConfig) -> None:
    run(cfg)


if __name__ == "__main__":
    main()
