"""Model-based RL with CADY: fit f^C, estimate the causal structure, fit f^D, plan with CEM.

    python recipes/cady_mbrl.py                      # Cartpole, defaults
    python recipes/cady_mbrl.py --config-name pusher seed=1
    python recipes/cady_mbrl.py resume=true          # continue a killed run

Trial 0 collects random actions; each planner trial 1..T refits both models on the replay
buffer (warm-started), re-estimates the structure, collects one episode with the planner as
the policy of a torchrl Collector (with ``fit.every_steps``, refitting again after every that
many steps of it, as mbrl-lib's PETS does every 50), then runs ``eval.episodes`` fixed-seed
evaluation episodes (``eval/return``, ``eval/success``; not added to the buffer). After the last
trial, MuJoCo and robotics configs render one evaluation episode (``final_episode.gif``).
Everything lands in ``run_dir``, which one run holds at a time and which a resume continues only
with the same settings (``run_folder.py``).
"""
from __future__ import annotations

import logging
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from tqdm.auto import tqdm

import adaptation as A
import config_schema as S
import run_folder as RF
import utils_cady_mbrl as U
import world_faults as F
from evaluation import evaluate_planner
from torchrl_cady import fit_cady, fit_world_model
from torchrl_cady.world_models import as_transitions, make_optimizer

CONFIG_DIR = str(Path(__file__).parent / "config")


def evaluate(model, data) -> dict:
    """Held-out NLL and one-step MSE of the mean, on an episode the model was not trained on."""
    obs, action, next_obs = as_transitions(data)
    with torch.no_grad():
        _, loc, _ = model.predict(obs, action)
        return {"model/nll_heldout": model.loss(obs, action, next_obs).item(),
                "model/mse_heldout": (loc - next_obs).pow(2).mean().item()}


def train(cfg: DictConfig) -> dict:
    """Run (or resume) the recipe in ``cfg.run_dir``: the config checked before anything is
    written, the folder locked for the run's life (a second run there refuses)."""
    cfg = S.checked(cfg)  # an unknown task, planning objective or exploration variable too, before the folder exists
    A.settings(cfg)  # the adapt block's rules across its keys
    with RF.RunFolder(cfg.run_dir) as folder, F.noting_interruption(folder):
        return _train(cfg, folder)


def _train(cfg: DictConfig, folder: RF.RunFolder) -> dict:
    run_dir = folder.path
    torch.set_num_threads(cfg.threads)
    if not cfg.progress:
        logging.getLogger("torchrl").setLevel(logging.WARNING)  # quiet storage-initialisation INFO lines
    task = U.resolve_task(cfg)
    truth = task.truth()
    U.seed_everything(cfg.seed)  # model initialisation; each trial reseeds below
    f_c, f_d = U.make_world_models(cfg, task)
    buffer = U.make_replay_buffer(cfg.task.random_steps + cfg.trials * cfg.task.max_steps)  # the whole run, nothing evicted
    fits = {"c": None, "d": None}  # optimiser of each model, kept for warm starts
    rows, start_trial, wall_before, logger_state = [], 0, 0.0, None

    # None for a new run; refuses a folder holding another run, or a resume with other settings
    ckpt = folder.open(OmegaConf.to_container(cfg, resolve=True), resume=cfg.resume,
                       absent_means=S.keys_added_later(cfg.model.name))
    if ckpt is not None:
        if f_c is not None:
            f_c.load_state_dict(ckpt["f_c"])
        f_d.load_state_dict(ckpt["f_d"])
        RF.restore_transitions(buffer, F.finite_saved_transitions(ckpt["buffer"], run_dir))  # sized for this config's trials
        for k, model in (("c", f_c), ("d", f_d)):
            if model is not None and ckpt["optim"][k] is not None:
                fits[k] = make_optimizer(model, lr=cfg.fit.lr, weight_decay=cfg.fit.weight_decay)
                fits[k].load_state_dict(ckpt["optim"][k])
        RF.set_rng_state(ckpt["rng"])
        rows, start_trial, wall_before, logger_state = ckpt["rows"], ckpt["trial"] + 1, ckpt["wall_s"], ckpt["logger"]
    RF.atomic_write_text(OmegaConf.to_yaml(cfg, resolve=True), run_dir / "config.yaml")
    logger = U.make_logger(cfg, run_dir, logger_state)
    if logger is not None and start_trial == 0:
        U.log_hparams(logger, OmegaConf.to_container(cfg, resolve=True))

    def refit(generator):
        """Refit the models on the whole buffer (warm-started); CADY: f^C, its structure, then f^D.
        Returns f^D's fit and f^C's epochs (None for PETS)."""
        fit_kw, dynamics_fit = U.fit_kwargs(cfg)
        if f_c is None:
            fit_d = fit_world_model(f_d, buffer, optimizer=fits["d"], generator=generator, progress=False, **fit_kw)
            fits["d"] = fit_d.optimizer
            return fit_d, None
        # CADY: fit f^C, estimate p from its attributions, then fit f^D
        # model.ig_data=random: attribute trial 0's random-action transitions only
        attribute = buffer[: rows[0]["train/env_steps"]] if cfg.model.ig_data == "random" else None
        result = fit_cady(f_c, f_d, buffer, fit=fit_kw, dynamics_fit=dynamics_fit, estimate=U.estimate_kwargs(cfg),
                          attribute=attribute, optimizers=(fits["c"], fits["d"]), generator=generator)
        fits["c"], fits["d"] = result.contribution.optimizer, result.dynamics.optimizer
        return result.dynamics, result.contribution.epochs

    every = cfg.fit.every_steps  # null: refit once per trial
    started = time.perf_counter()
    trials = tqdm(range(start_trial, cfg.trials + 1), desc=f"{cfg.task.name} trials", disable=not cfg.progress,
                  initial=start_trial, total=cfg.trials + 1)
    for trial in trials:
        # One explicit seeding point per trial: a resumed run replays exactly what it skipped.
        U.seed_everything(U.trial_seed(cfg.seed, trial))
        generator = torch.Generator().manual_seed(U.trial_seed(cfg.seed, trial))
        env = F.make_env(task, device=cfg.device, seed=U.trial_seed(cfg.seed, trial))  # ends an episode at a fault
        t0 = time.perf_counter()
        row = {"trial": trial}
        added = []  # steps the refits within the episode already put in the buffer (fit.every_steps)
        if trial == 0:
            episode, faults = F.cut_faults(U.collect_random(env, cfg.task.random_steps), task)
            plan_ms = float("nan")
        else:
            fit_d, epochs_c = refit(generator)
            row.update({"model/fit_epochs_d": fit_d.epochs, "model/train_nll_d": fit_d.train_losses[-1],
                        "time/fit_s": time.perf_counter() - t0})
            if epochs_c is not None:
                row["model/fit_epochs_c"] = epochs_c
            if f_c is not None and truth is not None:
                scored = U.structure_to_score(task, f_c, f_d, buffer, cfg, seed=U.trial_seed(cfg.seed, trial))
                row["causal/auroc"] = scored.auroc(truth)
                if task.weak_edges:  # true edges too small to identify (e.g. near upright)
                    row["causal/auroc_identifiable"] = scored.auroc(truth, task.identifiable_edges())
                row["causal/shd"] = scored.shd(truth)
            planner = U.make_planner(cfg, f_d, task, env.action_spec)
            adapter = A.episode_adapter(cfg, f_c, f_d, buffer, generator)  # None unless adapt.enabled
            with tqdm(total=cfg.task.max_steps, desc=f"trial {trial} steps", leave=False, disable=not cfg.progress) as bar:
                def between(steps):
                    buffer.extend(F.without_flags(steps))
                    added.append(steps.numel())
                    refit(generator)

                episode = U.collect_episode(env, planner, cfg.task.max_steps, cfg.collect_chunk, bar,
                                            every=every, between=between, watch=adapter)
                if added:
                    row["model/refits_within_trial"] = len(added)
                if adapter is not None:
                    row.update(adapter.metrics())
            episode, faults = F.cut_faults(episode, task)
            plan_ms = planner.timings.mean_ms  # the planner's own time per action, not the collector's
            row["planner/tied_fraction"] = planner.ties.fraction  # near 1: the objective cannot rank the candidates
            if episode.numel():
                row.update(evaluate(f_d, episode))
            # fixed-seed evaluation episodes (own seeds, RNG state restored: training is unchanged)
            row.update(evaluate_planner(task, planner, cfg, logger, trial,
                                          render_to=run_dir / "final_episode.gif" if trial == cfg.trials else None))
            if f_c is not None:
                png = run_dir / f"structure_trial{trial:02d}.png"
                f_d.structure.plot(png, truth=truth, title=f"{cfg.task.name}, trial {trial}")
                U.log_image(logger, "causal/structure", png, trial)
        env.close()
        row["data/nonfinite_transitions"] = faults.count
        F.warn_faults(faults, trial)
        buffer.extend(episode[sum(added):])  # what the refits within the episode did not add
        row.update({
            # trial 0 may hold several random episodes: its return is their mean
            "train/return": sum(returns := U.episode_returns(episode)) / len(returns),
            "train/episode_length": episode.numel() / len(returns),
            "train/env_steps": len(buffer), "time/plan_ms_per_action": plan_ms,
            "time/trial_s": time.perf_counter() - t0, "time/wall_s": wall_before + time.perf_counter() - started,
        })
        rows.append(row)
        if logger is not None:
            logger.log_metrics({k: v for k, v in row.items() if k != "trial"}, step=trial)
        trials.set_postfix(ret=f"{row['train/return']:.1f}")
        U.write_metrics(rows, run_dir)
        folder.save({  # tensors and plain data only; the config is added by the folder
            "trial": trial, "rows": rows, "wall_s": row["time/wall_s"], "f_c": f_c.state_dict() if f_c is not None else None, "f_d": f_d.state_dict(),
            "optim": {k: (v.state_dict() if v is not None else None) for k, v in fits.items()},
            "buffer": RF.transitions_state(buffer), "rng": RF.rng_state(),
            "logger": logger.state_dict() if logger is not None and hasattr(logger, "state_dict") else None,
        })
        if cfg.get("stop_after_trial") is not None and trial >= cfg.stop_after_trial:
            break  # used by the resume test to simulate a killed run

    U.plot_learning_curve(rows, run_dir / "learning_curve.png", f"{cfg.model.name} on {cfg.task.name}, seed {cfg.seed}")
    if f_c is not None:
        f_d.structure.plot(run_dir / "structure.png", truth=truth, title=f"final structure, {cfg.task.name}")
    if logger is not None and type(logger).__name__ == "WandbLogger":
        logger.experiment.finish()
    return {"rows": rows, "returns": [r["train/return"] for r in rows], "run_dir": str(run_dir),
            "auroc_final": rows[-1].get("causal/auroc"),
            "structure": f_d.structure.probs.tolist() if f_c is not None else None}


@hydra.main(config_path="config", config_name="cartpole", version_base=None)
def main(cfg: DictConfig) -> None:
    results = train(cfg)
    print(f"returns by trial: {[round(r, 1) for r in results['returns']]}")
    print(f"run folder: {results['run_dir']} (metrics.csv, learning_curve.png, structure.png, logs/)")


if __name__ == "__main__":
    main()
