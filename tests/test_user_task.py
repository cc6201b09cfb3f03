"""A task from the user's own package plugs into the recipe from the config, no edit of ours."""
import json
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))
import cady_mbrl  # noqa: E402

from torchrl_cady.envs import TASKS  # noqa: E402

TINY = ["trials=1", "task.random_steps=40", "task.max_steps=20", "planner.population=30", "planner.horizon=4",
        "planner.iterations=1", "fit.epochs=1", "model.ig_samples=100", "model.ig_steps=4", "progress=false",
        "logger.backend=none"]


def compose_with(tmp_path, *overrides):
    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "config"), version_base=None):
        return compose(config_name="custom", overrides=[*TINY, f"run_dir={tmp_path}", *overrides])


def test_recipe_takes_a_task_spec_from_a_user_package(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "tests"))
    cfg = compose_with(tmp_path, "+task.spec._target_=user_package.tasks.make_task", "+task.spec.name=mine")
    import utils_cady_mbrl as U
    from user_package.tasks import centred_reward

    task = U.resolve_task(cfg)
    assert task.name == "mine" and task.reward_fn is centred_reward  # what the planner will score with
    results = cady_mbrl.train(cfg)
    rows = json.loads((tmp_path / "metrics.json").read_text())
    assert len(results["returns"]) == 2 and "causal/auroc" in rows[-1]  # the user's true graph was used
    assert "mine" not in TASKS  # nothing was registered


def test_a_spec_target_that_builds_no_task_is_refused(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "tests"))
    cfg = compose_with(tmp_path, "+task.spec._target_=user_package.tasks.not_a_task")
    with pytest.raises(TypeError, match="task.spec must build a TaskSpec"):
        cady_mbrl.train(cfg)


def test_the_custom_config_without_a_spec_is_refused_naming_the_way_to_give_one(tmp_path):
    cfg = compose_with(tmp_path / "run")  # task.name=custom, no task.spec
    with pytest.raises(KeyError, match=r"unknown task 'custom'.*\+task\.spec\._target_=my_package\.make_task"):
        cady_mbrl.train(cfg)
    assert not (tmp_path / "run").exists()
