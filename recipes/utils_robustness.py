"""Pieces of the robustness experiments (``recipes/robustness.py``): cells on disk, trained models,
episodes on perturbed envs, the wheeled robot's data and models (its env, missions and kinematics
are the library's, in ``torchrl_cady.envs.diff_drive``; its controller is ``diff_drive_tools.py``'s).
The reports are in
``robustness_reports.py``.

Every experiment is a grid of *cells* (one episode, or one fine-tuning run). Each cell's result is
one JSON file written atomically (temporary file, then rename), so a killed run resumes where it
stopped and a finished cell is never run twice.
"""
from __future__ import annotations

import copy
import json
import re
from pathlib import Path
from typing import Callable, Sequence

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.envs import Compose, TransformedEnv

import config_schema as S
import run_folder as RF
import utils_cady_mbrl as U
import torchrl_cady.envs as envs
from diff_drive_tools import PurePursuit
from torchrl_cady.envs import diff_drive
from torchrl_cady import CADYWorldModel, CausalStructure, PETSWorldModel, fit_cady, fit_world_model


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
def train_with_recipe(task_name: str, overrides: Sequence[str], run_dir: Path, device: torch.device) -> Path:
    """Train with ``cady_mbrl.train`` into ``run_dir``: a cut run resumes, a finished one returns at
    once, and a run there with other settings is refused (the recipe compares them)."""
    import cady_mbrl

    cfg = U.compose_recipe(task_name, [*overrides, f"run_dir={run_dir}", "resume=true", "logger.backend=csv",
                                     "progress=false", f"device={device.type}"])
    cady_mbrl.train(cfg)
    return run_dir


def load_trained(run_dir: Path, device: torch.device):
    """``(training config, task functions, f^D)`` of a finished recipe run, f^D in eval mode on
    ``device``; the config (the checkpoint's own) gets the CPU as device, where the real envs step."""
    ckpt = RF.load_checkpoint(run_dir / "checkpoint.pt")  # tensors and plain data only, digest checked
    cfg = S.recipe_config(ckpt["config"])  # a config from before a key: the value those runs had
    cfg.device = "cpu"
    task = U.resolve_task(cfg)
    _, f_d = U.make_world_models(cfg, task)
    f_d.load_state_dict(ckpt["f_d"])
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
DIFF_DRIVE_NAMES = dict(state_names=diff_drive.DIFF_DRIVE_STATE_NAMES, action_names=diff_drive.DIFF_DRIVE_ACTION_NAMES)


def nominal_data(cfg: DictConfig, seeds: Sequence[int]) -> TensorDictBase:
    """Nominal pure-pursuit transitions, one random mission per seed."""
    d = cfg.diff_drive
    pieces = []
    for seed in seeds:
        env = diff_drive.make_mission_env(diff_drive.random_mission(seed, max_steps=d.episode_steps, **d.mission))
        pieces.append(run_episode(env, PurePursuit(**d.controller, seed=seed), d.episode_steps, seed))
    return torch.cat(pieces)


def make_diff_drive_model(kind: str, cady_mask_mode: str = "sample") -> nn.Module:
    """``cady``: the paper's Jackal CADY (theta, v, omega in, 1,638 parameters; masks sampled by
    default, as the paper's experiments (c) and (d) ran); ``pets``: 5 x 3 x 200; ``pets_s``: PETS (S), 2 x 3 x 4."""
    if kind == "cady":
        return CADYWorldModel.from_preset("diff_drive", *DIFF_DRIVE_NAMES.values(), mask_mode=cady_mask_mode)
    if kind in ("pets", "pets_s"):
        return PETSWorldModel.from_preset("cartpole" if kind == "pets" else "pets_s", 3, 2, member_propagation="ts1")
    raise ValueError(f"unknown diff-drive model {kind!r}; choose cady, pets or pets_s")


def fit_diff_drive_model(
    kind: str, data: TensorDictBase, cfg: DictConfig, seed: int, device: torch.device
) -> nn.Module:
    """Fit one model on ``data``; CADY as the paper does: f^C, Integrated Gradients, then f^D."""
    fit = OmegaConf.to_container(cfg.diff_drive.fit[kind])
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    model = make_diff_drive_model(kind, cfg.diff_drive.get("cady_mask_mode", "sample")).to(device)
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
    """The models fitted on nominal data, cached in ``diff_drive.models_dir`` (fitted once)."""
    root = Path(cfg.diff_drive.models_dir)
    root.mkdir(parents=True, exist_ok=True)
    data_path = root / "nominal_data.pt"
    data = _cached(data_path)
    if data is not None:
        data = TensorDict(data["data"], batch_size=data["batch_size"])
    else:
        data = nominal_data(cfg, [cfg.seed * 1000 + i for i in range(cfg.diff_drive.train_episodes)])
        RF.save_checkpoint({"data": data.to_dict(), "batch_size": list(data.batch_size)}, data_path)
    models = {}
    for kind in kinds:
        path = root / f"{kind}.pt"
        model = make_diff_drive_model(kind, cfg.diff_drive.get("cady_mask_mode", "sample"))
        state = _cached(path)
        if state is not None:
            model.load_state_dict(state)
            model = model.to(device).eval()
        else:
            model = fit_diff_drive_model(kind, data, cfg, cfg.seed, device)
            RF.save_checkpoint(model.state_dict(), path)
        models[kind] = model
    return models


def _cached(path: Path):
    """A cache file's content, or None when there is none or it cannot be used safely (old format,
    damaged, not plain data): it is a cache, so it is recomputed, never unpickled."""
    if not path.exists():
        return None
    try:
        return RF.load_checkpoint(path)
    except RF.CheckpointError as err:
        print(f"{err}: recomputing it")
        return None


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
