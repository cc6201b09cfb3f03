"""Checking a recipe config before anything is written: every key's type and range, the key named.

Types are exact: an integer setting takes an ``int`` (``true`` is a bool, not 1; ``2.0`` is a
float), a real-valued one an ``int`` or a finite ``float`` (NaN and inf are refused), a switch a
``bool``. Every problem found is reported at once, one line per key.

Example:
    >>> check_config({"seed": "abc", "trials": -1})
    Traceback (most recent call last):
    ...
    config_check.ConfigError: invalid config (nothing was written):
      seed: must be an integer in [0, 4294967295], got 'abc' (str)
      trials: must be an integer >= 0, got -1 (int)
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, Callable

from torchrl_cady.causal import ESTIMATORS
from torchrl_cady.planners import PARTICLE_REDUCTIONS
from torchrl_cady.world_models import CADY_MASK_MODES, LR_SCHEDULES, CADYWorldModel, PETSWorldModel
from torchrl_cady.world_models import CADY_PRESETS, PETS_PRESETS, STATE_PROPAGATIONS
from torchrl_cady.world_models.common import ACTIVATIONS

__all__ = ["ConfigError", "KEYS_ADDED_LATER", "check_config", "setting"]

Rule = Callable[[Any], "str | None"]  # None: fine; otherwise what is wrong


class ConfigError(ValueError):
    """One or more config keys are invalid; the message names each."""


def _got(value) -> str:
    return f"got {value!r} ({type(value).__name__})"


def integer(low: int | None = None, high: int | None = None, *, optional: bool = False) -> Rule:
    span = f" in [{low}, {high}]" if high is not None else (f" >= {low}" if low is not None else "")

    def rule(v):
        if v is None and optional:
            return None
        if type(v) is not int or (low is not None and v < low) or (high is not None and v > high):
            return f"must be an integer{span}{' or null' if optional else ''}, {_got(v)}"
        return None

    return rule


def real(low: float | None = None, high: float | None = None, *, low_open: bool = False, high_open: bool = False,
         optional: bool = False) -> Rule:
    span = f" in {'(' if low_open else '['}{low}, {high}{')' if high_open else ']'}" if high is not None else (
        f" {'>' if low_open else '>='} {low}" if low is not None else "")

    def rule(v):
        if v is None and optional:
            return None
        ok = type(v) in (int, float) and math.isfinite(v)
        ok = ok and (low is None or (v > low if low_open else v >= low)) and (high is None or (v < high if high_open else v <= high))
        return None if ok else f"must be a finite number{span}{' or null' if optional else ''}, {_got(v)}"

    return rule


def boolean(v) -> str | None:
    return None if type(v) is bool else f"must be true or false, {_got(v)}"


def text(v) -> str | None:
    return None if type(v) is str and v else f"must be a non-empty string, {_got(v)}"


def choice(*options) -> Rule:
    def rule(v):
        return None if any(v == o and type(v) is type(o) for o in options) else f"must be one of {list(options)}, {_got(v)}"

    return rule


def widths(v) -> str | None:
    """Hidden-layer widths: null (the default's) or a list of positive integers ([]: linear decoders)."""
    if v is None or (type(v) in (list, tuple) and all(type(h) is int and h >= 1 for h in v)):
        return None
    return f"must be null or a list of positive integers, {_got(v)}"


def names(v) -> str | None:
    """Variable names: null (every variable) or a non-empty list of distinct non-empty strings."""
    if v is None or (type(v) in (list, tuple) and v and all(type(s) is str and s for s in v) and len(set(v)) == len(v)):
        return None
    return f"must be null or a non-empty list of distinct variable names, {_got(v)}"


def device(v) -> str | None:
    import torch

    if type(v) is not str:
        return f"must be a device name such as cpu or cuda, {_got(v)}"
    try:
        d = torch.device(v)
    except (RuntimeError, ValueError):
        return f"must be a device name such as cpu or cuda, {_got(v)}"
    if d.type == "cuda" and not torch.cuda.is_available():
        return f"{v!r} is not available on this machine (no CUDA device)"
    return None


COMMON: dict[str, Rule] = {
    "seed": integer(0, 2**32 - 1), "trials": integer(0), "device": device, "threads": integer(1),
    "resume": boolean, "run_dir": text, "progress": boolean, "collect_chunk": integer(1),
    "stop_after_trial": integer(0, optional=True),
    "task.name": text, "task.random_steps": integer(1), "task.max_steps": integer(1),
    "planner.name": choice("cem", "mppi"), "planner.population": integer(2), "planner.horizon": integer(1),
    "planner.iterations": integer(1), "planner.particles": integer(1), "planner.objective": text,
    "planner.propagation": choice(*STATE_PROPAGATIONS),
    "planner.particle_reduction": choice(*PARTICLE_REDUCTIONS),
    "planner.exploration_weight": real(0.0), "planner.exploration_variables": names,
    "planner.noise_correlation": real(0.0, 1.0, high_open=True),  # absent: either planner's own default
    "fit.epochs": integer(1), "fit.batch_size": integer(1), "fit.lr": real(0.0, low_open=True),
    "fit.lr_schedule": choice(*LR_SCHEDULES),
    "fit.tol": real(0.0), "fit.weight_decay": real(0.0), "fit.dynamics_weight_decay": real(0.0, optional=True),
    "fit.every_steps": integer(1, optional=True),
    "model.name": choice("cady", "pets"),
    "logger.backend": choice("wandb", "csv", "tensorboard", "none", "", None),
    "eval.episodes": integer(0), "eval.seed": integer(0), "eval.render": boolean,
}
PLANNER: dict[str, dict[str, Rule]] = {
    "cem": {"planner.elite_ratio": real(0.0, 1.0, low_open=True), "planner.alpha": real(0.0, 1.0, high_open=True),
            "planner.min_std": real(0.0)},
    "mppi": {"planner.inverse_temperature": real(0.0, low_open=True), "planner.noise_std": real(0.0, low_open=True)},
}
MODEL: dict[str, dict[str, Rule]] = {
    "cady": {"model.activation": choice(*ACTIVATIONS),
             "model.encoder": choice("dense", "per_feature"), "model.contribution_members": integer(1),
             "model.members": integer(1), "model.member_propagation": choice(*CADYWorldModel.member_propagations),
             "model.contribution_encoder": choice("dense", "per_feature", None),
             "model.rho_min": real(0.0, 0.5, low_open=True, high_open=True), "model.ig_steps": integer(1),
             "model.ig_samples": integer(1, optional=True), "task.preset": choice(*CADY_PRESETS, None),
             "model.mask_mode": choice(*CADY_MASK_MODES), "model.estimator": choice(*ESTIMATORS),
             "model.ig_data": choice("all", "random"), "model.hidden_sizes": widths,
             "model.contribution_hidden_sizes": widths},
    "pets": {"model.preset": choice(*PETS_PRESETS), "model.propagation": choice(*PETSWorldModel.member_propagations)},
}
#: Keys added to the recipe after runs were made without them, and what such a run did: the value
#: an absent key stands for when the recipe reads an older config (a checkpoint's) and when a
#: resume compares the checkpoint's settings with today's (``run_folder.changed_settings``).
KEYS_ADDED_LATER: dict[str, Any] = {
    "model.contribution_members": 1, "model.contribution_encoder": None, "model.contribution_hidden_sizes": None,
    "model.mask_mode": "sample", "model.estimator": "paper", "model.ig_data": "all",
    "planner.objective": "reward", "planner.propagation": "sample",
    "fit.dynamics_weight_decay": None, "fit.every_steps": None,  # f^D with f^C's decay; one refit per trial
    "model.members": 1, "model.member_propagation": "moment", "planner.particle_reduction": "mean",
    "planner.exploration_weight": 0.0, "planner.exploration_variables": None, "fit.lr_schedule": "constant",
}
OPTIONAL = {"stop_after_trial", "planner.inverse_temperature", "planner.noise_std", "planner.noise_correlation",
            "eval.episodes", "eval.seed", "eval.render", "model.hidden_sizes", *KEYS_ADDED_LATER}  # keys a config may lack: configs written before them


def setting(cfg, key: str):
    """``cfg``'s value of the dotted ``key``, or for a key of :data:`KEYS_ADDED_LATER` that an
    older config lacks, what runs did before it."""
    try:
        return _get(cfg, key)
    except KeyError:
        return KEYS_ADDED_LATER[key]


def _get(config: Mapping, key: str):
    """The value of the dotted ``key`` in a nested mapping (a plain dict or a DictConfig)."""
    node = config
    for part in key.split("."):
        if not isinstance(node, Mapping) or part not in node:
            raise KeyError(key)
        node = node[part]
    return node


def check_config(config) -> None:
    """Raise a :class:`ConfigError` naming every invalid key of a recipe config (a DictConfig,
    resolved here, or a plain dict); return ``None`` when all are valid. Reads nothing from disk
    and writes nothing: the recipe calls it first."""
    if not isinstance(config, dict):
        from omegaconf import OmegaConf

        config = OmegaConf.to_container(config, resolve=True)
    rules = dict(COMMON)
    planner, model = config.get("planner", {}).get("name"), config.get("model", {}).get("name")
    rules.update(PLANNER.get(planner, {}))
    rules.update(MODEL.get(model, {}))
    problems = []
    for key, rule in rules.items():
        try:
            value = _get(config, key)
        except KeyError:
            if key not in OPTIONAL and "." in key and key.split(".")[0] in config:
                problems.append(f"{key}: missing")
            continue
        problem = rule(value)
        if problem:
            problems.append(f"{key}: {problem}")
    if not problems and planner == "cem":
        p = config["planner"]
        if int(p["elite_ratio"] * p["population"]) < 1:
            problems.append(f"planner.elite_ratio: int(elite_ratio * population) = int({p['elite_ratio']} * "
                            f"{p['population']}) elites; it must be at least 1: raise elite_ratio or population")
    if problems:
        raise ConfigError("invalid config (nothing was written):\n  " + "\n  ".join(problems))
