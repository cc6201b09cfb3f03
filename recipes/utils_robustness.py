"""Pieces of the robustness experiments (``recipes/robustness.py``): cells on disk, trained models,
episodes on perturbed envs, the wheeled robot's data and models, and the reports.

Every experiment is a grid of *cells* (one episode, or one fine-tuning run). Each cell's result is
one JSON file written atomically (temporary file, then rename), so a killed run resumes where it
stopped and a finished cell is never run twice.
"""
from __future__ import annotations

import copy
import csv
import io
import json
import math
import re
from pathlib import Path
from typing import Callable, Sequence

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.envs import Compose, GymEnv, TransformedEnv

import utils_cady_mbrl as U
import torchrl_cady.envs as envs
from torchrl_cady import CADYWorldModel, CausalStructure, PETSWorldModel, fit_cady, fit_world_model
from torchrl_cady.envs.diff_drive import wrap_angle

RECIPE_CONFIG_DIR = Path(__file__).resolve().parent / "config"


def pick_device(name: str) -> torch.device:
    """``"auto"``: the GPU when there is one, else the CPU."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


# --- cells -------------------------------------------------------------------------------------
class CellStore:
    """One JSON file per cell under ``root``; :meth:`run` computes a cell only when its file is missing."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)

    def path(self, key: dict) -> Path:
        name = ",".join(f"{k}={v}" for k, v in key.items())
        return self.root / (re.sub(r"[^A-Za-z0-9_.=,-]", "_", name) + ".json")

    def run(self, key: dict, compute: Callable[[], dict]) -> dict:
        path = self.path(key)
        if path.exists():
            return json.loads(path.read_text())
        row = {**key, **compute()}
        U.atomic_write_text(json.dumps(row, indent=1), path)
        return row


# --- models of the model-based RL recipe -------------------------------------------------------
def compose_recipe(config_name: str, overrides: Sequence[str]) -> DictConfig:
    """The config of ``recipes/cady_mbrl.py`` for ``overrides``, inside or outside a Hydra app."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    if GlobalHydra.instance().is_initialized():
        return compose(config_name=config_name, overrides=list(overrides))
    with initialize_config_dir(config_dir=str(RECIPE_CONFIG_DIR), version_base=None):
        return compose(config_name=config_name, overrides=list(overrides))


def train_with_recipe(task_name: str, overrides: Sequence[str], run_dir: Path, device: torch.device) -> Path:
    """Train with ``cady_mbrl.train`` into ``run_dir`` unless a finished run is there (a cut one resumes)."""
    import cady_mbrl

    cfg = compose_recipe(task_name, [*overrides, f"run_dir={run_dir}", "resume=true", "logger.backend=csv",
                                     "progress=false", f"device={device.type}"])
    metrics = run_dir / "metrics.json"
    if not (metrics.exists() and json.loads(metrics.read_text())[-1]["trial"] >= cfg.trials):
        cady_mbrl.train(cfg)
    return run_dir


def load_trained(run_dir: Path, device: torch.device):
    """``(training config, task functions, f^D)`` of a finished recipe run, f^D in eval mode on
    ``device``; the config's device becomes the CPU, where the real envs step."""
    cfg = OmegaConf.load(run_dir / "config.yaml")
    cfg.device = "cpu"
    task = U.resolve_task(cfg)
    _, f_d = U.make_world_models(cfg, task)
    f_d.load_state_dict(torch.load(run_dir / "checkpoint.pt", map_location="cpu", weights_only=False)["f_d"])
    return cfg, task, f_d.to(device).eval()


def make_eval_planner(train_cfg: DictConfig, model: nn.Module, task: dict, action_spec, overrides: dict):
    """The recipe's planner for ``model``, with ``overrides`` of its ``planner`` settings."""
    cfg = OmegaConf.merge(train_cfg, {"planner": dict(overrides or {})})
    return U.make_planner(cfg, model, task, action_spec)


# --- episodes under perturbations --------------------------------------------------------------
def perturbation(condition: str, *, max_steps: int, fraction: float, variance: float, seed: int):
    """The transform of a condition name: ``nominal``, ``frozen_<index>`` or ``noise``."""
    if condition == "nominal":
        return None
    if condition.startswith("frozen_"):
        return envs.FrozenSensor(int(condition.split("_")[1]), start_fraction=fraction, max_steps=max_steps)
    if condition == "noise":
        return envs.ObservationNoise(variance=variance, seed=seed)
    raise ValueError(f"unknown condition {condition!r}")


def run_episode(env, policy, max_steps: int, seed: int) -> TensorDictBase:
    """One episode (until done or ``max_steps``), env and torch seeded with ``seed``."""
    env.set_seed(seed)
    torch.manual_seed(seed)
    with torch.no_grad():
        return env.rollout(max_steps, policy, break_when_any_done=True)


def with_transforms(env, *transforms):
    """``env`` in a :class:`TransformedEnv` with the given transforms (``None`` entries skipped)."""
    return TransformedEnv(env, Compose(*[t for t in transforms if t is not None]))


# --- the wheeled robot -------------------------------------------------------------------------
DIFF_DRIVE_NAMES = dict(state_names=envs.DIFF_DRIVE_STATE_NAMES, action_names=envs.DIFF_DRIVE_ACTION_NAMES)


def random_mission(seed: int, *, waypoints: int, arena: float, min_gap: float, reach_radius: float,
                   max_steps: int) -> envs.Mission:
    """Waypoints uniform in ``[-arena, arena]^2``, each at least ``min_gap`` from the previous one;
    the start at the origin with a uniform heading (so the data covers every heading)."""
    g = torch.Generator().manual_seed(seed)
    points, last = [], torch.zeros(2)
    while len(points) < waypoints:
        p = (torch.rand(2, generator=g) * 2 - 1) * arena
        if float((p - last).norm()) >= min_gap:
            points.append(tuple(p.tolist()))
            last = p
    heading = float((torch.rand((), generator=g) * 2 - 1) * math.pi)
    return envs.Mission(points, start=(0.0, 0.0, heading), reach_radius=reach_radius, max_steps=max_steps,
                        name=f"random{seed}")


def diff_drive_env(mission: envs.Mission | str):
    """The torchrl env of a mission, with ``waypoint_index``, ``target``, ``success`` and
    ``distance_travelled`` from the info dict in every tensordict."""
    if isinstance(mission, str):
        env = GymEnv(envs.DIFF_DRIVE_ENV_ID, mission=mission)
    else:
        env = GymEnv(envs.DIFF_DRIVE_ENV_ID, waypoints=mission.waypoints, start=mission.start,
                     reach_radius=mission.reach_radius, max_steps=mission.max_steps)
    env.auto_register_info_dict()
    return env


class PurePursuit:
    """Steers at the env's active waypoint (``target`` in the tensordict) with exploration noise.

    ``v = speed * max(cos e, 0)``, ``omega = turn_gain * e`` for the heading error ``e``, plus
    Gaussian noise of std ``noise`` on each; with probability ``random_prob`` a uniform random
    action instead. Clipped to the robot's bounds.

    The env's heading is continuous (never wrapped), and turning the short way to each waypoint
    would let it drift without bound (to +-12 rad over 4,000 steps): a model would then have to
    learn ``cos theta`` over many periods. So the desired heading is taken within ``pi`` of a
    centre ``c`` drawn uniformly in ``[-pi, pi)`` per controller, ``e = c + wrap(bearing - c) -
    theta``: the robot sometimes turns the long way round, and its heading stays in ``[c - pi,
    c + pi]``, so data from several seeds covers ``[-2 pi, 2 pi]``.
    """

    def __init__(self, *, speed: float, turn_gain: float, noise: Sequence[float], random_prob: float, seed: int) -> None:
        self.speed, self.turn_gain, self.random_prob = float(speed), float(turn_gain), float(random_prob)
        self.noise = torch.as_tensor(list(noise), dtype=torch.float32)
        self.high = torch.tensor([envs.diff_drive.V_MAX, envs.diff_drive.OMEGA_MAX])
        self.generator = torch.Generator().manual_seed(seed)
        self.centre = float((torch.rand((), generator=self.generator) * 2 - 1) * math.pi)

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        obs, target = td["observation"], td["target"]
        bearing = torch.atan2(target[1] - obs[1], target[0] - obs[0])
        error = self.centre + wrap_angle(bearing - self.centre) - obs[2]
        action = torch.stack([self.speed * error.cos().clamp_min(0.0), self.turn_gain * error])
        action = action + self.noise * torch.randn(2, generator=self.generator)
        if float(torch.rand((), generator=self.generator)) < self.random_prob:
            action = (torch.rand(2, generator=self.generator) * 2 - 1) * self.high
        return td.set("action", torch.maximum(torch.minimum(action, self.high), -self.high))


def drive(env, controller: PurePursuit, steps: int, seed: int) -> TensorDictBase:
    """``steps`` transitions of ``controller`` on ``env`` (fewer if the mission ends first)."""
    env.set_seed(seed)
    with torch.no_grad():
        return env.rollout(steps, controller, break_when_any_done=True)


def nominal_data(cfg: DictConfig, seeds: Sequence[int]) -> TensorDictBase:
    """Nominal pure-pursuit transitions, one random mission per seed."""
    d = cfg.diff_drive
    pieces = []
    for seed in seeds:
        mission = random_mission(seed, max_steps=d.episode_steps, **d.mission)
        pieces.append(drive(diff_drive_env(mission), PurePursuit(**d.controller, seed=seed), d.episode_steps, seed))
    return torch.cat(pieces)


def make_diff_drive_model(kind: str) -> nn.Module:
    """``cady``: the paper's Jackal CADY (theta, v, omega in, 1,638 parameters); ``pets``: 5 x 3 x 200;
    ``pets_s``: PETS (S), 2 x 3 x 4."""
    if kind == "cady":
        return CADYWorldModel.from_preset("diff_drive", *DIFF_DRIVE_NAMES.values())
    if kind in ("pets", "pets_s"):
        return PETSWorldModel.from_preset("cartpole" if kind == "pets" else "pets_s", 3, 2, propagation="ts1")
    raise ValueError(f"unknown diff-drive model {kind!r}; choose cady, pets or pets_s")


def fit_diff_drive_model(kind: str, data: TensorDictBase, cfg: DictConfig, seed: int, device: torch.device) -> nn.Module:
    """Fit one model on ``data``; CADY as the paper does: f^C, Integrated Gradients, then f^D."""
    fit = OmegaConf.to_container(cfg.diff_drive.fit[kind])
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    model = make_diff_drive_model(kind).to(device)
    data = data.to(device)
    if kind == "cady":
        f_c = CADYWorldModel.from_preset("diff_drive", *DIFF_DRIVE_NAMES.values(),
                                         structure=CausalStructure.full(**DIFF_DRIVE_NAMES)).to(device)
        ig = cfg.diff_drive.ig
        fit_cady(f_c, model, data, fit=fit, estimate=dict(steps=ig.steps, max_samples=ig.samples, rho_min=ig.rho_min),
                 generator=g)
    else:
        fit_world_model(model, data, generator=g, progress=False, **fit)
    return model.eval()


def diff_drive_models(cfg: DictConfig, kinds: Sequence[str], device: torch.device) -> dict[str, nn.Module]:
    """The models fitted on nominal data, cached in ``diff_drive.models_dir`` (fitted once);
    ``truth`` is the env's own kinematics, a perfect model for reference."""
    root = Path(cfg.diff_drive.models_dir)
    root.mkdir(parents=True, exist_ok=True)
    data_path = root / "nominal_data.pt"
    if data_path.exists():
        data = torch.load(data_path, weights_only=False)
    else:
        data = nominal_data(cfg, [cfg.seed * 1000 + i for i in range(cfg.diff_drive.train_episodes)])
        U.atomic_save(data, data_path)
    models = {}
    for kind in kinds:
        if kind == "truth":
            models[kind] = DiffDriveKinematics()
            continue
        path = root / f"{kind}.pt"
        model = make_diff_drive_model(kind)
        if path.exists():
            model.load_state_dict(torch.load(path, map_location="cpu", weights_only=False))
            model = model.to(device).eval()
        else:
            model = fit_diff_drive_model(kind, data, cfg, cfg.seed, device)
            U.atomic_save(model.state_dict(), path)
        models[kind] = model
    return models


@torch.no_grad()
def one_step_mse(model: nn.Module, data: TensorDictBase, samples: int) -> float:
    """MSE (raw units, mean over state variables) of the predictive mean against the true next
    state; the mean averages ``samples`` predictions (over causal masks / ensemble members)."""
    device = next(model.parameters()).device
    obs, action, target = (data.get(k).to(device) for k in ("observation", "action", ("next", "observation")))
    loc = torch.stack([model.predict(obs, action)[1] for _ in range(samples)]).mean(0)
    return (loc - target).pow(2).mean().item()


def finetuned(model: nn.Module, data: TensorDictBase, settings: DictConfig, seed: int) -> nn.Module:
    """A copy of ``model`` fine-tuned on ``data`` for a fixed number of epochs; normalisers and
    (for CADY) the causal structure stay as learned on the nominal data."""
    model = copy.deepcopy(model)
    fit_world_model(model, data.to(next(model.parameters()).device), tol=0.0, fit_normalizers=False,
                    generator=torch.Generator().manual_seed(seed), progress=False, **settings)
    return model.eval()


class SyncedPlanner(TensorDictModuleBase):
    """A planner whose :class:`~torchrl_cady.envs.DiffDriveObjective` follows the env's active
    waypoint: before every call, ``objective.set_index`` reads ``waypoint_index`` (the real env's
    info, true even under observation noise) from the tensordict."""

    def __init__(self, planner, objective: envs.DiffDriveObjective, index_key: str = "waypoint_index") -> None:
        super().__init__()
        self.planner, self.objective, self.index_key = planner, objective, index_key
        self.in_keys = [*planner.in_keys, index_key]
        self.out_keys = list(planner.out_keys)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        self.objective.set_index(td.get(self.index_key))
        return self.planner(td)


class DiffDriveKinematics(nn.Module):
    """The env's own kinematics behind the world-model ``predict`` interface (a perfect model)."""

    state_dim, action_dim = 3, 2

    def predict(self, obs, action, mask=None, *, generator=None):
        next_obs = envs.diff_drive_dynamics(obs, action)
        return next_obs, next_obs, torch.zeros_like(next_obs)


# --- reports -----------------------------------------------------------------------------------
def mean(values) -> float:
    values = [v for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))]
    return sum(values) / len(values) if values else float("nan")


def std(values) -> float:
    values = [v for v in values if v is not None and not math.isnan(v)]
    if len(values) < 2:
        return float("nan")
    m = sum(values) / len(values)
    return math.sqrt(sum((v - m) ** 2 for v in values) / (len(values) - 1))


def write_report(rows: list[dict], columns: Sequence[str], stem: Path, title: str, note: str = "") -> str:
    """``stem.csv`` (every column of ``rows``) and ``stem.md`` (``columns``); returns the markdown."""
    stem.parent.mkdir(parents=True, exist_ok=True)
    keys = list(dict.fromkeys(k for row in rows for k in row))
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=keys)
    writer.writeheader()
    writer.writerows(rows)
    U.atomic_write_text(buffer.getvalue(), stem.with_suffix(".csv"))

    def fmt(v):
        if isinstance(v, float):
            return "nan" if math.isnan(v) else f"{v:.4g}"
        return str(v)

    lines = [f"**{title}**", "", "| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(fmt(row.get(c, "")) for c in columns) + " |" for row in rows]
    if note:
        lines += ["", note]
    text = "\n".join(lines) + "\n"
    U.atomic_write_text(text, stem.with_suffix(".md"))
    return text


def pyplot():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def grouped_bars(ax, groups: Sequence[str], series: dict[str, Sequence[float]], errors: dict | None = None) -> None:
    """Bars of each series side by side for every group."""
    width = 0.8 / max(len(series), 1)
    for k, (name, values) in enumerate(series.items()):
        x = [i + (k - (len(series) - 1) / 2) * width for i in range(len(groups))]
        ax.bar(x, values, width, label=name, yerr=None if errors is None else errors.get(name), capsize=2)
    ax.set_xticks(range(len(groups)))
    ax.set_xticklabels(groups, rotation=30, ha="right", fontsize=8)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y")
