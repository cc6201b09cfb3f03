"""Result records: one small JSON file per measured result, under ``docs/results/data/``.

    import records                       # from a benchmark run as ``python benchmarks/x.py``
    records.write_record({...})          # validates, then writes <family>/<task>/<model>[__<condition>].json
    records.load_records()               # every committed record, validated
    records.is_stale(record)             # the depends_on entries today's defaults no longer match

A record's fields, said once (all required unless marked optional):

- ``family``: one of :data:`FAMILIES`; ``task``: a registry task or synthetic system name;
  ``model``: "cady", "full", "pets", "cady_fixed", "simulator", "random", "zero_action", ...;
  ``condition``: null or a label such as "frozen:x_dot", "noise:0.05";
- ``metric`` (a short label), ``higher_is_better`` (bool);
- ``values``: {"<seed>": number}, one number per training seed;
- ``episodes`` (optional): {"<seed>": [number, ...]}; ``reference`` (optional): the relative path
  of the nominal record a degradation is measured against; ``reduction`` (optional): the label of
  a reduced setting, e.g. "PETS planner 200 x 5 (paper 500 x 20)";
- ``overrides``: the recipe overrides against the task config's defaults;
- ``depends_on``: {"<source>:<key>": value}, the defaults the result was measured under; source is
  a recipe config name and a key of the config it composes ("cartpole:model.mask_mode"; a group's
  file composes under its package: "fit/fast:fit.lr_schedule") or "library" with a
  public callable and one of its keyword arguments ("library:fit_world_model.lr_schedule");
- ``code_version`` (``git describe --always --tags --dirty``), ``date`` ("YYYY-MM-DD"),
  ``command`` (what produced it), ``page`` (the docs page that explains it, relative to docs/).
"""
from __future__ import annotations

import datetime
import functools
import importlib
import inspect
import json
import math
import os
import re
import subprocess
import tempfile
from pathlib import Path
from typing import Any, Sequence

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA_ROOT = ROOT / "docs" / "results" / "data"
CONFIG_DIR = ROOT / "recipes" / "config"

FAMILIES = ("task_return", "robustness", "intervention", "causal_recovery", "compute", "planning_speed")
REQUIRED = {
    "family": str, "task": str, "model": str, "condition": (str, type(None)), "metric": str,
    "higher_is_better": bool, "values": dict, "overrides": list, "depends_on": dict,
    "code_version": str, "date": str, "command": str, "page": str,
}
OPTIONAL = {"episodes": dict, "reference": str, "reduction": str}
NAME = re.compile(r"^[a-z0-9_.-]+$")
DATE = re.compile(r"^\d{4}-\d{2}-\d{2}$")
#: where ``library:<name>`` is looked up when the name carries no module path
LIBRARY_MODULES = ("torchrl_cady", "torchrl_cady.world_models", "torchrl_cady.causal", "torchrl_cady.planners",
                   "torchrl_cady.envs", "torchrl_cady.procedure")
ABSENT = "absent"  # how a key today's code no longer has reads in a staleness entry


class RecordError(ValueError):
    """A record breaks the contract; the message names the field and the rule."""


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def validate(record: dict) -> dict:
    """Check ``record`` against the contract and hand it back.

    Raises:
        RecordError: naming the first field that is missing, of the wrong type or out of its rule.
    """
    if not isinstance(record, dict):
        raise RecordError(f"a record is a dict, got {type(record).__name__}")
    for field, kind in REQUIRED.items():
        if field not in record:
            raise RecordError(f"record lacks the required field {field!r}")
        if not isinstance(record[field], kind):
            raise RecordError(f"field {field!r} must be {_kind_name(kind)}, got {record[field]!r}")
    for field, kind in OPTIONAL.items():
        if field in record and not isinstance(record[field], kind):
            raise RecordError(f"field {field!r} must be {_kind_name(kind)}, got {record[field]!r}")
    unknown = sorted(set(record) - set(REQUIRED) - set(OPTIONAL))
    if unknown:
        raise RecordError(f"unknown field(s) {unknown}; the fields are {sorted([*REQUIRED, *OPTIONAL])}")
    if record["family"] not in FAMILIES:
        raise RecordError(f"field 'family' must be one of {FAMILIES}, got {record['family']!r}")
    for field in ("task", "model"):
        if not NAME.match(record[field]):
            raise RecordError(f"field {field!r} must match [a-z0-9_.-]+, got {record[field]!r}")
    if record["condition"] == "":
        raise RecordError("field 'condition' is null or a non-empty label, got ''")
    if not record["values"]:
        raise RecordError("field 'values' needs at least one seed")
    for seed, value in record["values"].items():
        if not (isinstance(seed, str) and seed.isdigit()):
            raise RecordError(f"field 'values': seed keys are digit strings, got {seed!r}")
        if not _is_number(value):
            raise RecordError(f"field 'values': seed {seed} must be a finite number, got {value!r}")
    for seed, episodes in record.get("episodes", {}).items():
        if not (isinstance(seed, str) and seed.isdigit()):
            raise RecordError(f"field 'episodes': seed keys are digit strings, got {seed!r}")
        if not (isinstance(episodes, list) and episodes and all(_is_number(v) for v in episodes)):
            raise RecordError(f"field 'episodes': seed {seed} must be a non-empty list of finite numbers")
    if not all(isinstance(o, str) for o in record["overrides"]):
        raise RecordError(f"field 'overrides' must be a list of strings, got {record['overrides']!r}")
    for entry in record["depends_on"]:
        source, _, key = entry.partition(":")
        if not source or not key:
            raise RecordError(f"field 'depends_on': entry {entry!r} is not '<source>:<key>'")
        if source == "library" and "." not in key:
            raise RecordError(f"field 'depends_on': entry {entry!r} is not 'library:<callable>.<kwarg>'")
    if not DATE.match(record["date"]):
        raise RecordError(f"field 'date' must be YYYY-MM-DD, got {record['date']!r}")
    for field in ("code_version", "command", "page"):
        if not record[field].strip():
            raise RecordError(f"field {field!r} must not be empty")
    if record["page"].startswith("/") or ".md" not in record["page"]:
        raise RecordError(f"field 'page' is a docs page relative to docs/ (e.g. 'tasks.md'), got {record['page']!r}")
    return record


def _kind_name(kind) -> str:
    kinds = kind if isinstance(kind, tuple) else (kind,)
    return " or ".join("null" if k is type(None) else k.__name__ for k in kinds)


def condition_slug(condition: str | None) -> str:
    """The file-name form of a condition: lower case, every run of other characters than
    [a-z0-9_.] as one '-' ("frozen:x_dot" -> "frozen-x_dot")."""
    if condition is None:
        return ""
    return re.sub(r"[^a-z0-9_.]+", "-", condition.lower()).strip("-")


def record_path(record: dict, root: Path = DATA_ROOT) -> Path:
    """Where ``record`` lives: ``<root>/<family>/<task>/<model>[__<condition>].json``."""
    slug = condition_slug(record["condition"])
    name = record["model"] + (f"__{slug}" if slug else "")
    return Path(root) / record["family"] / record["task"] / f"{name}.json"


def write_record(record: dict, root: Path = DATA_ROOT) -> Path:
    """Validate ``record`` and write it atomically (a temp file, then ``os.replace``): sorted keys,
    indent 1, a trailing newline. Returns its path.

    Raises:
        RecordError: the record breaks the contract (the message names the field).
    """
    validate(record)
    path = record_path(record, root)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(record, sort_keys=True, indent=1) + "\n"
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as handle:
            handle.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def load_records(root: Path = DATA_ROOT) -> list[dict]:
    """Every record under ``root``, validated, in path order.

    Raises:
        RecordError: a file breaks the contract or lies at another path than its fields give.
    """
    root = Path(root)
    out = []
    for path in sorted(root.rglob("*.json")):
        try:
            record = validate(json.loads(path.read_text()))
        except (RecordError, json.JSONDecodeError) as error:
            raise RecordError(f"{path.relative_to(root)}: {error}") from None
        if record_path(record, root) != path:
            raise RecordError(f"{path.relative_to(root)}: its fields place it at "
                              f"{record_path(record, root).relative_to(root)}")
        out.append(record)
    return out


def mean_ci(values: Sequence[float], *, confidence: float = 0.95, seed: int = 0) -> tuple[float, float, float]:
    """The mean of ``values`` and a percentile bootstrap interval of it (``scipy.stats.bootstrap``,
    9,999 resamples drawn with ``seed``); for one value or identical values, low = high = mean.

    Raises:
        ValueError: ``values`` is empty or not finite.
    """
    data = np.asarray(list(values), dtype=float)
    if data.size == 0:
        raise ValueError("mean_ci needs at least one value")
    if not np.isfinite(data).all():
        raise ValueError(f"mean_ci needs finite values, got {data.tolist()}")
    mean = float(data.mean())
    if data.size == 1 or np.all(data == data[0]):
        return mean, mean, mean
    from scipy.stats import bootstrap

    result = bootstrap((data,), np.mean, n_resamples=9999, confidence_level=confidence, method="percentile",
                       rng=np.random.default_rng(seed))
    return mean, float(result.confidence_interval.low), float(result.confidence_interval.high)


def code_version() -> str:
    """``git describe --always --tags --dirty`` of this checkout."""
    return subprocess.run(["git", "describe", "--always", "--tags", "--dirty"], cwd=ROOT, check=True,
                          capture_output=True, text=True).stdout.strip()


def today() -> str:
    """Today's date (UTC) as YYYY-MM-DD."""
    return datetime.datetime.now(datetime.timezone.utc).date().isoformat()


@functools.lru_cache(maxsize=None)
def _recipe_config(name: str) -> dict:
    from omegaconf import OmegaConf

    import tasks  # noqa: F401  (beside this module: puts the recipes on the path)
    import utils_cady_mbrl as U  # composes with the recipe's schema registered

    if not (CONFIG_DIR / f"{name}.yaml").exists():
        raise RecordError(f"depends_on names the recipe config {name!r}, which recipes/config/ lacks")
    return OmegaConf.to_container(U.compose_recipe(name), resolve=False)


def _library_callable(name: str):
    if "." in name and name.split(".")[0] == "torchrl_cady":
        module, _, attr = name.rpartition(".")
        return getattr(importlib.import_module(module), attr)
    for module in LIBRARY_MODULES:
        found = getattr(importlib.import_module(module), name, None)
        if found is not None:
            return found
    raise RecordError(f"depends_on names library:{name}, which none of {LIBRARY_MODULES} exports")


def library_parameter(target, kwarg: str) -> inspect.Parameter | None:
    """``kwarg`` of a function's or class's signature; a class whose ``__init__`` passes
    ``**kwargs`` on is searched along its bases (a planner's ``population`` is its base class's)."""
    if inspect.isclass(target):
        callables = [c.__init__ for c in inspect.getmro(target) if "__init__" in vars(c)]
    else:
        callables = [target]
    for function in callables:
        parameters = inspect.signature(function).parameters
        if kwarg in parameters:
            return parameters[kwarg]
        if not any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters.values()):
            return None
    return None


def current_default(entry: str):
    """Today's value of a depends_on entry: the composed recipe config's key, or the library
    callable's keyword default; :data:`ABSENT` when today's code has no such key."""
    source, _, key = entry.partition(":")
    if source == "library":
        name, _, kwarg = key.rpartition(".")
        parameter = library_parameter(_library_callable(name), kwarg)
        if parameter is None or parameter.default is inspect.Parameter.empty:
            return ABSENT
        return parameter.default
    value = _recipe_config(source)
    for part in key.split("."):
        if not isinstance(value, dict) or part not in value:
            return ABSENT
        value = value[part]
    return value


def _same(a, b) -> bool:
    if _is_number(a) and _is_number(b):
        return math.isclose(a, b, rel_tol=1e-12, abs_tol=0.0)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b


def is_stale(record: dict) -> list[str]:
    """The ``depends_on`` entries of ``record`` whose value differs from today's default, in the
    record's key order (empty: the record still describes today's code)."""
    return [entry for entry, value in record["depends_on"].items() if not _same(value, current_default(entry))]


def stale_note(record: dict) -> str | None:
    """"STALE (<key> was <v>, now <w>; ...)" for a stale record, else None."""
    stale = is_stale(record)
    if not stale:
        return None
    parts = [f"{entry} was {_show(record['depends_on'][entry])}, now {_show(current_default(entry))}"
             for entry in stale]
    return f"STALE ({'; '.join(parts)})"


def _show(value) -> str:
    return "null" if value is None else str(value)
