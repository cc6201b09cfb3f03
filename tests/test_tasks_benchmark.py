"""``benchmarks/tasks.py --smoke``: every plannable task with every model, one tiny real run each."""
import importlib.util
import json
from pathlib import Path

import pytest

PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "tasks.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("benchmark_tasks", PATH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_plannable_tasks_are_the_registered_ones_with_a_reward(bench):
    from torchrl_cady.envs import TASKS

    tasks = bench.plannable_tasks()
    assert "diff_drive" not in tasks and TASKS["diff_drive"].reward_fn is None
    assert {"cartpole", "pusher", "inverted_pendulum", "reacher", "point_maze", "fetch_reach"} <= set(tasks)


def test_smoke_runs_every_task_and_model_with_finite_values(bench, capsys):
    result = bench.main(["--smoke"])
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert json.loads(last) == json.loads(json.dumps(result))
    assert set(result["tasks"]) == set(bench.plannable_tasks())
    for name, entry in result["tasks"].items():
        assert {"cady", "pets", "full", "random", "zero_action", "seconds"} <= set(entry), name
        assert all(len(entry[m]) == 1 for m in bench.DEFAULT_MODELS)  # one planner trial
    assert set(result["tasks"]["fetch_reach"]["success"]) == set(bench.DEFAULT_MODELS)
    assert bench.check_finite(result) == []


def test_check_finite_finds_nan_and_missing(bench):
    assert bench.check_finite({"a": {"cady": [1.0, None], "x": float("nan")}}) == ["tasks.a.cady[1]=None", "tasks.a.x=nan"]
