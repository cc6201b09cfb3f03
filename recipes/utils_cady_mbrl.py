"""Builders for the CADY model-based RL recipe (task, models, planner, collection, logger, metrics),
and the config, table and figure helpers that every recipe and benchmark shares. Evaluation
episodes and rendering: ``evaluation.py``."""
from __future__ import annotations

import csv
import io
import json
import math
import os
import random
from functools import partial
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs.utils import RandomPolicy

import config_schema  # noqa: F401  (registers the recipe's schema with Hydra before compose_recipe)
from run_folder import atomic_write_text, flatten
from torchrl_cady import CADYWorldModel, CausalStructure, PETSWorldModel, estimate_causal_structure
from torchrl_cady.causal import shadow_names
from torchrl_cady.envs import TaskSpec, get_task
from torchrl_cady.planners import CEMPlanner, MPPIPlanner


# --- tasks, models, planner -------------------------------------------------------------------
def resolve_task(cfg) -> TaskSpec:
    """The task's spec: ``task.spec`` (a Hydra ``_target_`` node: a user's own TaskSpec from their
    own package) when given, else the registered ``task.name``."""
    if cfg.task.get("spec") is not None:
        from hydra.utils import instantiate

        task = instantiate(cfg.task.spec)
        if not isinstance(task, TaskSpec):
            raise TypeError(f"task.spec must build a TaskSpec, got {type(task).__name__}")
        return task
    try:
        return get_task(cfg.task.name)
    except KeyError as error:  # the recipe's way to give one: a spec in the config
        raise KeyError(f"{error.args[0]}; a task of your own package: +task.spec._target_=my_package.make_task "
                       f"(docs/byo_env.md)") from None


def make_world_models(cfg, task: TaskSpec):
    """``(f^C, f^D)``: CADY's fully wired contribution model and its dynamics model (p = 0.5 at
    first); for PETS there is no contribution model, ``(None, ensemble)``."""
    names = dict(state_names=task.state_names, action_names=task.action_names)
    if cfg.model.name == "pets":
        n, p = len(task.state_names), len(task.action_names)
        ensemble = PETSWorldModel.from_preset(cfg.model.preset, n, p, member_propagation=cfg.model.propagation)
        return None, task.wrap_model(ensemble).to(cfg.device)
    if cfg.model.name != "cady":
        raise ValueError(f"unknown model {cfg.model.name!r}; choose cady or pets")
    kwargs = dict(activation=cfg.model.activation)
    if cfg.model.get("hidden_sizes") is not None:
        kwargs["hidden_sizes"] = tuple(cfg.model.hidden_sizes)
    preset = cfg.task.get("preset")
    # preset null (the new tasks): the class defaults, exercised as a user would get them
    make = partial(CADYWorldModel.from_preset, preset) if preset is not None else CADYWorldModel
    members = cfg.model.contribution_members
    f_c_encoder = cfg.model.contribution_encoder or cfg.model.encoder
    f_c_kwargs = dict(kwargs)
    if cfg.model.contribution_hidden_sizes is not None:  # null: f^D's widths (the paper's f^C is a copy of f^D)
        f_c_kwargs["hidden_sizes"] = tuple(cfg.model.contribution_hidden_sizes)
    f_c_names = names
    if cfg.model.estimator == "shadow":  # f^C reads shadow inputs too, at f^D's widths
        f_c_kwargs.setdefault("hidden_sizes", make(*names.values()).hidden_sizes)
        f_c_names = dict(names, action_names=(*task.action_names, *shadow_names(*names.values())))
    f_c = make(*f_c_names.values(), structure=CausalStructure.full(**f_c_names), members=members,
               encoder=f_c_encoder, **f_c_kwargs)
    mask_mode = cfg.model.mask_mode
    f_d = make(*names.values(), mask_mode=mask_mode, encoder=cfg.model.encoder, members=cfg.model.members,
               member_propagation=cfg.model.member_propagation, **kwargs)
    return task.wrap_model(f_c).to(cfg.device), task.wrap_model(f_d).to(cfg.device)


MPPI_KEYS = ("inverse_temperature", "noise_std")  # the planner's own defaults otherwise


def exploration_dims(names, task: TaskSpec) -> list[int] | None:
    """The observation entries of ``planner.exploration_variables`` (names; null: every entry)."""
    if names is None:
        return None
    known = task.all_observation_names
    unknown = [name for name in names if name not in known]
    if unknown:
        raise ValueError(f"planner.exploration_variables: {unknown} are not variables of task {task.name!r}; "
                         f"it has {list(known)}")
    return [known.index(name) for name in names]


def make_planner(cfg, model, task: TaskSpec, action_spec):
    p = cfg.planner
    reward_fn = task.objective(cfg.planner.objective)  # "reward": the env's own
    common = dict(horizon=p.horizon, population=p.population, iterations=p.iterations, particles=p.particles,
                  particle_reduction=cfg.planner.particle_reduction,
                  exploration_weight=cfg.planner.exploration_weight,
                  exploration_dims=exploration_dims(cfg.planner.exploration_variables, task),
                  propagation=cfg.planner.propagation)
    if p.get("noise_correlation") is not None:  # either planner's own default otherwise (CEM 0, MPPI 0.4)
        common["noise_correlation"] = p.noise_correlation
    if p.name == "cem":
        return CEMPlanner(model, reward_fn, task.termination_fn, action_spec,
                          elite_ratio=p.elite_ratio, alpha=p.alpha, min_std=p.min_std, **common)
    if p.name == "mppi":
        return MPPIPlanner(model, reward_fn, task.termination_fn, action_spec,
                           **{k: p[k] for k in MPPI_KEYS if p.get(k) is not None}, **common)
    raise ValueError(f"unknown planner {p.name!r}; choose cem or mppi")


def make_replay_buffer(size: int) -> TensorDictReplayBuffer:
    """A buffer of ``size`` transitions (size it to the whole run: nothing is evicted)."""
    return TensorDictReplayBuffer(storage=LazyTensorStorage(size))


# --- collection --------------------------------------------------------------------------------
def collect_random(env, steps: int):
    """``steps`` random-action frames through a Collector (episodes reset as they end)."""
    collector = Collector(env, RandomPolicy(env.action_spec), frames_per_batch=steps, total_frames=steps)
    data = next(iter(collector))
    collector.shutdown()
    return data.reshape(-1)


def collect_episode(env, policy, max_steps: int, chunk: int, bar=None, every: int | None = None, between=None,
                    watch=None):
    """One episode (until done or ``max_steps``) with ``policy`` through a Collector.

    ``watch(batch)``, when given, sees every batch of the episode in order as it arrives
    (``adapt.enabled``: the change detector, which may refit the policy's model in place).

    With ``every``, ``between(steps)`` is called after each ``every`` steps of an episode that goes
    on, with the steps collected since its last call (the recipe adds them to the replay buffer and
    refits the model the policy plans with: mbrl-lib's retraining every 50 env steps)."""
    # The collector appends the planner's TensorDictPrimer (its warm-start plan) to the env.
    frames = chunk if every is None else math.gcd(chunk, every)  # so that the steps meet every multiple of every
    collector = Collector(env, policy, frames_per_batch=frames, total_frames=-1, auto_register_policy_transforms=True)
    pieces, steps, handed = [], 0, 0  # handed: pieces already passed to between
    for batch in collector:
        batch = batch.reshape(-1)
        done = batch["next", "done"].reshape(-1).nonzero()
        if done.numel():
            batch = batch[: done[0].item() + 1]
        batch = batch[: max_steps - steps]
        pieces.append(batch)
        steps += batch.numel()
        if watch is not None:
            watch(batch)
        if bar is not None:
            bar.update(batch.numel())
        if done.numel() or steps >= max_steps:
            break
        if every is not None and steps % every == 0:
            between(torch.cat(pieces[handed:]))
            handed = len(pieces)
    collector.shutdown()
    return torch.cat(pieces)


# --- evaluation --------------------------------------------------------------------------------
# --- logging -----------------------------------------------------------------------------------
def episode_returns(data) -> list[float]:
    """Returns of the episodes in ``data`` (a trailing unfinished episode counts too)."""
    reward = data["next", "reward"].reshape(-1)
    done = data["next", "done"].reshape(-1)
    ends = done.nonzero().flatten().tolist()
    if not ends or ends[-1] != reward.numel() - 1:
        ends.append(reward.numel() - 1)
    starts = [0] + [e + 1 for e in ends[:-1]]
    return [reward[s : e + 1].sum().item() for s, e in zip(starts, ends)]


def make_logger(cfg, run_dir: Path, state: dict | None = None):
    backend = cfg.logger.backend
    if backend in (None, "none", ""):
        return None
    from torchrl.record.loggers import get_logger

    kwargs = {}
    if backend == "wandb":
        kwargs["wandb_kwargs"] = {"mode": os.environ.get("WANDB_MODE", cfg.logger.mode), "project": cfg.logger.project,
                                  "dir": str(run_dir)}
    return get_logger(backend, logger_name=str(run_dir / "logs"),
                      experiment_name=f"{cfg.task.name}_{cfg.model.name}_seed{cfg.seed}", state_dict=state, **kwargs)


def log_hparams(logger, config: dict) -> None:
    """TensorBoard's ``add_hparams`` takes flat scalars only: nested keys become ``planner/horizon``."""
    if type(logger).__name__ == "TensorboardLogger":
        config = {k: v if isinstance(v, (int, float, str, bool)) else str(v) for k, v in flatten(config, sep="/").items()}
    logger.log_hparams(config)


def log_image(logger, name: str, path: Path, step: int) -> None:
    """torchrl's loggers have no image method: each backend's own API writes the PNG."""
    if logger is None:
        return
    kind = type(logger).__name__
    if kind == "WandbLogger":
        import wandb

        logger.experiment.log({name: wandb.Image(str(path)), "trial": step})
    elif kind == "TensorboardLogger":
        import matplotlib.image

        image = matplotlib.image.imread(str(path))[..., :3]
        logger.experiment.add_image(name, image, step, dataformats="HWC")
    # the CSV logger keeps only scalars: the PNG stays in the run folder


def log_video(logger, name: str, path: Path, step: int) -> None:
    """A GIF to wandb (as a file: no moviepy needed); other backends keep it in the run folder only."""
    if logger is not None and type(logger).__name__ == "WandbLogger":
        import wandb

        logger.experiment.log({name: wandb.Video(str(path), format="gif"), "trial": step})


def structure_to_score(task: TaskSpec, f_c, f_d, buffer, cfg, seed: int) -> CausalStructure:
    """The structure an AUROC is scored on: ``f^D``'s, or, for a task whose true graph holds only
    on some transitions (``task.truth_holds``: PointMaze away from its walls), one estimated from
    ``f^C`` on those transitions alone."""
    if task.truth_holds is None:
        return f_d.structure
    data = buffer[:]
    keep = task.truth_holds(data["observation"], data["action"], data["next", "observation"]).reshape(-1)
    if not keep.any():
        return f_d.structure
    return estimate_causal_structure(f_c, data[keep], **estimate_kwargs(cfg), generator=torch.Generator().manual_seed(seed))


def fit_kwargs(cfg) -> tuple[dict, dict | None]:
    """``(fit, dynamics_fit)``: the keyword arguments of every refit (``fit_world_model``'s, and
    ``fit_cady``'s ``fit``) and those of f^D's fit that differ (``None``: none), from ``cfg.fit``."""
    fit = dict(epochs=cfg.fit.epochs, batch_size=cfg.fit.batch_size, lr=cfg.fit.lr,
               lr_schedule=cfg.fit.lr_schedule, tol=cfg.fit.tol, patience=cfg.fit.patience,
               weight_decay=cfg.fit.weight_decay)
    dynamics_decay = cfg.fit.dynamics_weight_decay  # null: f^C's
    return fit, None if dynamics_decay is None else dict(weight_decay=dynamics_decay)


def estimate_kwargs(cfg) -> dict:
    """The keyword arguments of CADY's structure estimate (``fit_cady``'s ``estimate``), from ``cfg.model``."""
    return dict(steps=cfg.model.ig_steps, rho_min=cfg.model.rho_min, max_samples=cfg.model.ig_samples,
                estimator=cfg.model.estimator)


def trial_seed(seed: int, trial: int) -> int:
    """The seed of trial ``trial`` of a run seeded ``seed``: its RNGs, its env and its structure
    estimate; distinct for every (seed, trial) with trial < 1,000,003."""
    return seed * 1_000_003 + trial


def seed_everything(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


# --- configs, tables and figures: shared by the recipes and the benchmarks ------------------------
CONFIG_DIR = Path(__file__).resolve().parent / "config"


def compose_recipe(config_name: str, overrides: Sequence[str] = ()):
    """The recipe config ``config/<config_name>.yaml`` with Hydra ``overrides``, inside a Hydra app
    (whose config folder is this one: the recipes' scripts) or outside one."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    if GlobalHydra.instance().is_initialized():
        return compose(config_name=config_name, overrides=list(overrides))
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
        return compose(config_name=config_name, overrides=list(overrides))


def write_table(rows: list[dict], stem: Path, formats: Sequence[str] = ("csv", "json")) -> None:
    """``rows`` as ``<stem>.csv`` (a column per key, in first-seen order) and ``<stem>.json``, each
    written atomically; the folder is created."""
    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    if "csv" in formats:
        buffer = io.StringIO()
        writer = csv.DictWriter(buffer, fieldnames=list(dict.fromkeys(k for row in rows for k in row)))
        writer.writeheader()
        writer.writerows(rows)
        atomic_write_text(buffer.getvalue(), stem.parent / f"{stem.name}.csv")
    if "json" in formats:
        atomic_write_text(json.dumps(rows, indent=1), stem.parent / f"{stem.name}.json")


def write_metrics(rows: list[dict], run_dir: Path) -> None:
    write_table(rows, run_dir / "metrics")


def pyplot():
    """matplotlib's pyplot on the Agg backend (figures to files, no display)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: Path, dpi: int = 120) -> None:
    """``fig`` laid out tightly, written to ``path`` (the folder is created) and closed."""
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    pyplot().close(fig)


def plot_learning_curve(rows: list[dict], path: Path, title: str) -> None:
    fig, ax = pyplot().subplots(figsize=(5, 3.2))
    ax.plot([r["trial"] for r in rows], [r["train/return"] for r in rows], marker="o", label="training episode")
    evaluated = [r for r in rows if math.isfinite(r.get("eval/return", math.nan))]
    if evaluated:
        ax.plot([r["trial"] for r in evaluated], [r["eval/return"] for r in evaluated], marker="s",
                label="evaluation (mean of fixed-seed episodes)")
        ax.legend(fontsize=8)
    ax.set_xlabel("trial (0 = random actions)")
    ax.set_ylabel("episode return")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    save_figure(fig, path)
