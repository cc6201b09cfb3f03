"""The schema of the model-based RL recipe's config (``cady_mbrl.py``): Hydra structured configs.

Registered in Hydra's ConfigStore and first in the defaults lists of ``config/base.yaml`` and
``config/model/*.yaml``, the dataclasses make Hydra refuse a wrong type and an unknown key while
it composes. :func:`checked`, the one validation point, refuses the rest before anything is
written: a key added with ``+`` that the schema lacks, a value out of its range (the fields'
``metadata``), and every model and planner setting that the library refuses when it builds the
world models and the planner. Hydra runs it before it creates the run folder
(:class:`CheckConfig`); ``cady_mbrl.train`` runs it for configs built in Python.

A field's default is what runs made before its key did: an older config loads with it
(:func:`recipe_config`), and a resume compares an absent key as it (:func:`keys_added_later`).

Example:
    >>> recipe_config({"model": {"name": "pets"}, "trials": "ten"})
    Traceback (most recent call last):
    ...
    config_schema.ConfigError: invalid config (nothing was written):
      trials: Value 'ten' of type 'str' could not be converted to Integer
    >>> keys_added_later("cady")["planner.propagation"]  # what runs did before the key existed
    'sample'
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, List, Optional

from hydra.core.config_store import ConfigStore
from hydra.experimental.callback import Callback
from omegaconf import MISSING, DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from adaptation import AdaptConfig
from run_folder import flatten
from torchrl_cady.causal import ESTIMATORS
from torchrl_cady.checks import check_number
from torchrl_cady.world_models import LR_SCHEDULES

__all__ = ["CheckConfig", "ConfigError", "RecipeConfig", "checked", "keys_added_later", "recipe_config"]


class ConfigError(ValueError):
    """One or more config keys are invalid; the message names each, with its rule and value."""


def _rule(default=MISSING, **rule):
    """A field checked by ``rule``: check_number's range arguments or ``choices``; ``optional``: null passes."""
    return field(default=default, metadata=rule)


def _at_least(low, default=MISSING, **rule):  # an integer >= low
    return _rule(default, low=low, integer=True, **rule)


# --- the schema --------------------------------------------------------------------------------
@dataclass
class TaskConfig:
    name: str = MISSING  # a registered task (``torchrl_cady.envs.TASKS``), or the name of ``spec``'s
    random_steps: int = _at_least(1)  # trial 0: random-action steps
    max_steps: int = _at_least(1)  # episode length of a planner trial
    env_id: Optional[str] = None  # the gymnasium id, for people: the task spec builds the env
    preset: Optional[str] = None  # CADY's architecture preset; null: the class defaults
    spec: Optional[Any] = None  # a Hydra ``_target_`` node building a TaskSpec of the user's package


@dataclass
class PlannerConfig:
    """The planner's settings; the planner checks them itself when it is built (:func:`checked`)."""

    name: str = MISSING  # cem | mppi
    population: int = MISSING
    horizon: int = MISSING
    iterations: int = MISSING
    particles: int = MISSING
    elite_ratio: float = MISSING  # CEM
    alpha: float = MISSING  # CEM
    min_std: float = MISSING  # CEM
    objective: str = "reward"
    propagation: str = "sample"
    particle_reduction: str = "mean"
    exploration_weight: float = 0.0
    exploration_variables: Optional[List[str]] = None
    noise_correlation: Optional[float] = None  # null: each planner's own default (CEM 0, MPPI 0.4)
    inverse_temperature: Optional[float] = None  # MPPI; null: its default
    noise_std: Optional[float] = None  # MPPI; null: its default


@dataclass
class FitConfig:
    """Every refit's settings, checked here: the library checks them when a fit starts, after trial 0 is written."""
    epochs: int = _at_least(1)
    batch_size: int = _at_least(1)
    lr: float = _rule(low=0.0, low_open=True)
    tol: float = _rule(low=0.0)
    patience: int = _at_least(1)
    weight_decay: float = _rule(low=0.0)
    lr_schedule: str = _rule("constant", choices=LR_SCHEDULES)
    dynamics_weight_decay: Optional[float] = _rule(None, low=0.0, optional=True)  # null: weight_decay
    every_steps: Optional[int] = _at_least(1, None, optional=True)  # null: one refit per trial


@dataclass
class CADYModelConfig:
    """CADY's f^C and f^D (their classes check their settings); the estimate's settings are checked here."""

    name: str = MISSING
    activation: str = MISSING
    encoder: str = MISSING
    rho_min: float = _rule(low=0.0, high=0.5, low_open=True, high_open=True)
    ig_steps: int = _at_least(1)
    ig_samples: Optional[int] = _at_least(1, optional=True)
    hidden_sizes: Optional[List[int]] = None
    contribution_members: int = 1
    contribution_encoder: Optional[str] = None
    contribution_hidden_sizes: Optional[List[int]] = None
    mask_mode: str = "sample"
    estimator: str = _rule("paper", choices=ESTIMATORS)
    ig_data: str = _rule("all", choices=("all", "random"))
    members: int = 1
    member_propagation: str = "moment"


@dataclass
class PETSModelConfig:
    name: str = MISSING
    preset: str = MISSING
    propagation: str = MISSING
    # CADY's keys that task configs set (cartpole.yaml, pusher.yaml), unused by PETS
    ig_data: Optional[str] = None
    ig_samples: Optional[int] = None


@dataclass
class LoggerConfig:
    backend: Optional[str] = _rule(choices=("wandb", "csv", "tensorboard", "none", "", None), optional=True)
    project: str = MISSING
    mode: str = MISSING  # wandb's mode, unless WANDB_MODE says otherwise


@dataclass
class EvalConfig:
    episodes: int = _at_least(0, 5)
    seed: int = _at_least(0, 1_000_000)
    render: bool = False


@dataclass
class RecipeConfig:
    seed: int = _rule(low=0, high=2**32 - 1, integer=True)
    trials: int = _at_least(0)
    device: str = MISSING
    threads: int = _at_least(1)
    resume: bool = MISSING
    run_dir: str = MISSING
    progress: bool = MISSING
    collect_chunk: int = _at_least(1)
    stop_after_trial: Optional[int] = _at_least(0, None, optional=True)
    task: TaskConfig = field(default_factory=TaskConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    fit: FitConfig = field(default_factory=FitConfig)
    model: Any = MISSING  # a MODELS node, chosen by model.name
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    adapt: AdaptConfig = field(default_factory=AdaptConfig)


MODELS = {"cady": CADYModelConfig, "pets": PETSModelConfig}

_store = ConfigStore.instance()
_store.store(name="recipe_schema", node=RecipeConfig)
for _name, _node in MODELS.items():
    _store.store(group="schema/model", name=_name, node=_node)


# --- loading and checking ----------------------------------------------------------------------
def _invalid(problems: list[str]) -> ConfigError:
    return ConfigError("invalid config (nothing was written):\n  " + "\n  ".join(problems))


def _schema(model_name) -> DictConfig:
    if model_name not in MODELS:
        raise _invalid([f"model.name: must be one of {list(MODELS)}, got {model_name!r}"])
    return OmegaConf.structured(RecipeConfig(model=MODELS[model_name]()))


def recipe_config(config) -> DictConfig:
    """``config`` (a DictConfig, Hydra's node dropped, or a plain dict such as a checkpoint's)
    merged onto the schema: typed, with every key a config may lack filled in.

    Raises:
        ConfigError: naming a key of the wrong type or one the schema does not know.
    """
    data = OmegaConf.to_container(config) if OmegaConf.is_config(config) else dict(config)
    data.pop("hydra", None)  # Hydra's node (the callback's config has it) resolves only inside a job
    data = OmegaConf.to_container(OmegaConf.create(data), resolve=True)
    schema = _schema((data.get("model") or {}).get("name"))
    try:
        return OmegaConf.merge(schema, data)
    except OmegaConfBaseException as error:
        raise _invalid([f"{error.full_key}: {error.msg.splitlines()[0]}"]) from None


def keys_added_later(model_name: str) -> dict:
    """The keys a config may lack, dotted, and the value an absent one stands for (its default)."""
    defaults = flatten(OmegaConf.to_container(_schema(model_name)))
    return {key: value for key, value in defaults.items() if value != "???"}


def _range_problems(node, prefix: str = "") -> list[str]:
    problems = []
    for f in dataclasses.fields(node):
        key, value, rule = f"{prefix}{f.name}", getattr(node, f.name), dict(f.metadata)
        if dataclasses.is_dataclass(value):
            problems += _range_problems(value, f"{key}.")
        elif rule and not (rule.pop("optional", False) and value is None):
            choices = rule.pop("choices", None)
            if choices is not None and value not in choices:
                problems.append(f"{key}: must be one of {list(choices)}, got {value!r}")
            elif choices is None:
                try:
                    check_number(key, value, **rule)
                except ValueError as error:
                    problems.append(str(error).replace(f"{key} must", f"{key}: must", 1))
    return problems


def _device_problems(device: str) -> list[str]:
    import torch

    try:
        cuda = torch.device(device).type == "cuda"
    except (RuntimeError, ValueError):
        return [f"device: must be a device name such as cpu or cuda, got {device!r}"]
    if cuda and not torch.cuda.is_available():
        return [f"device: {device!r} is not available on this machine (no CUDA device)"]
    return []


#: The config's key of a planner argument that a library message names first, where they differ.
_PLANNER_ARGUMENTS = {"exploration_dims": "exploration_variables", "elite": "elite_ratio"}


def _library_problems(cfg: DictConfig, task) -> list[str]:
    """What the library refuses when the recipe builds its world models and its planner from
    ``cfg`` (on the CPU: the values are checked, not the device)."""
    import utils_cady_mbrl as U

    probe = OmegaConf.merge(cfg, {"device": "cpu"})
    try:
        f_d = U.make_world_models(probe, task)[1]
    except (TypeError, ValueError) as error:
        return [f"model: {error}"]
    env = task.make_env()
    try:
        U.make_planner(probe, f_d, task, env.action_spec)
    except (TypeError, ValueError) as error:
        message, first = str(error), str(error).split(" ")[0]
        first = _PLANNER_ARGUMENTS.get(first, first)
        key = f"planner.{first}" if first in cfg.planner else "planner"
        return [message if message.startswith("planner.") else f"{key}: {message}"]
    finally:
        env.close()
    return []


def checked(config) -> DictConfig:
    """``config`` loaded onto the schema (:func:`recipe_config`), every value checked in its range
    and by the library, which builds the world models and the planner from it; the task resolved
    (an unknown one raises its own error). Writes nothing.

    Returns:
        The typed config, the keys an older config lacks filled in.

    Raises:
        ConfigError: naming every invalid key, with its rule and its value.
    """
    cfg = recipe_config(config)
    problems = [f"{key}: missing" for key in sorted(OmegaConf.missing_keys(cfg))]
    if problems:
        raise _invalid(problems)
    problems = _range_problems(OmegaConf.to_object(cfg)) + _device_problems(cfg.device)
    import utils_cady_mbrl as U

    problems += _library_problems(cfg, U.resolve_task(cfg))
    if problems:
        raise _invalid(problems)
    return cfg


class CheckConfig(Callback):
    """Hydra callback: :func:`checked` on the composed config before Hydra creates the job's
    folder (``hydra.run.dir`` is the run folder), so a bad config leaves nothing behind. Hydra
    turns a callback's exceptions into warnings, so a refusal ends the process (exit status 1)."""

    def on_run_start(self, config: DictConfig, **kwargs: Any) -> None:
        try:
            checked(config)
        except Exception as error:  # an unknown task (KeyError) or task.spec (TypeError, ImportError) too
            raise SystemExit(f"{type(error).__name__}: {error}") from None
