"""Faults of the world (recipes/world_faults.py and the library's nonfinite option): a sensor that
drops out, a saved buffer holding NaN, a motor driver that fails, a MuJoCo simulation that goes
unstable. The run goes on, or stops naming the error and resumes."""
import doctest
import json
import math
import shutil
import sys
import warnings
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))
import cady_mbrl  # noqa: E402
import run_folder as RF  # noqa: E402
import world_faults as F  # noqa: E402
from test_user_task import compose_with  # noqa: E402
from user_package import faulty  # noqa: E402

from torchrl_cady import CADYWorldModel, CausalStructure, fit_cady, fit_world_model  # noqa: E402

DROPOUT = ["+task.spec._target_=user_package.faulty.sensor_dropout_task", "trials=2", "eval.episodes=2",
           "logger.backend=csv"]  # x_dot reads NaN at step 10 of every episode
DRIVER = ["+task.spec._target_=user_package.faulty.failing_driver_task", "trials=2", "eval.episodes=0"]


def scores(rows):
    return [{k: v for k, v in r.items() if not k.startswith("time/")} for r in rows]


def train_warned(cfg):
    """``cady_mbrl.train(cfg)`` and the messages of the fault warnings it gave."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", F.WorldFaultWarning)
        results = cady_mbrl.train(cfg)
    return results, [str(w.message) for w in caught if issubclass(w.category, F.WorldFaultWarning)]


def saved_buffer(run_dir):
    state = RF.load_checkpoint(Path(run_dir) / "checkpoint.pt")["buffer"]
    return TensorDict(state["data"], batch_size=[state["size"]])


def all_finite(buffer):
    return all(bool(torch.isfinite(v).all()) for v in buffer.values(True, True) if v.is_floating_point())


@pytest.fixture(scope="module")
def dropout_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("dropout")
    results, messages = train_warned(compose_with(run_dir, *DROPOUT))
    return run_dir, results, messages


def test_docstring_examples():  # recipes/ is outside pytest's doctest paths
    assert doctest.testmod(F).failed == 0


# --- the loop: a sensor that drops out ---------------------------------------------------------
def test_a_sensor_dropout_cuts_its_episodes_and_the_run_finishes(dropout_run):
    run_dir, results, messages = dropout_run
    rows = json.loads((run_dir / "metrics.json").read_text())
    assert len(rows) == 3 and rows == json.loads(json.dumps(results["rows"]))  # trial 0 and both planner trials
    cut = [r["data/nonfinite_transitions"] for r in rows]
    assert cut[0] >= 1 and rows[0]["train/env_steps"] == 40 - cut[0]  # 40 random steps, the NaN ones out
    assert cut[1:] == [1, 1] and [r["train/episode_length"] for r in rows[1:]] == [9, 9]  # cut at step 10
    assert [r["eval/nonfinite_episodes"] for r in rows[1:]] == [2, 2]
    assert all(math.isfinite(r["eval/return"]) and r["eval/return"] <= 9 for r in rows[1:])  # scored up to the cut
    buffer = saved_buffer(run_dir)
    assert len(buffer) == rows[-1]["train/env_steps"] and all_finite(buffer)
    assert F.FAULT_KEY not in buffer.keys() and ("next", F.FAULT_KEY) not in buffer.keys(True)
    assert int(buffer["next", "truncated"].sum()) == sum(cut)  # each cut episode ends truncated, at its last finite step
    assert len(messages) == 3
    for trial, (message, count) in enumerate(zip(messages, cut)):
        assert message.startswith(f"trial {trial}: {count} collected transition")
        assert f"non-finite x_dot at step{'s' if count > 1 else ''} {', '.join(['10'] * count)}" in message
    logged = list((run_dir / "logs").rglob("data/nonfinite_transitions.csv"))
    assert logged and len(logged[0].read_text().strip().splitlines()) == 3  # the logger has it per trial


def test_a_saved_buffer_holding_nan_resumes_without_it(dropout_run, tmp_path):
    """A folder whose buffer holds NaN transitions (as runs before the loop cut them left it),
    written through the project's checkpoint writer, resumes with one more trial."""
    run_dir = tmp_path / "run"
    shutil.copytree(dropout_run[0], run_dir)
    state = RF.load_checkpoint(run_dir / "checkpoint.pt")
    data = state["buffer"]["data"]
    data["next"]["observation"][5, 1] = math.nan  # a dropout, as the old loop stored it: next, then current
    data["observation"][6, 1] = math.nan
    data["next"]["reward"][20] = math.inf
    RF.save_checkpoint(state, run_dir / "checkpoint.pt")
    results, messages = train_warned(compose_with(run_dir, *DROPOUT, "resume=true", "trials=3"))
    size = state["buffer"]["size"]
    assert messages[0] == (f"{run_dir}: the saved replay buffer holds 3 of {size} transitions with NaN or inf values; "
                           f"they were dropped, and the run resumes on the other {size - 3}")
    assert len(results["rows"]) == 4 and results["rows"][3]["train/env_steps"] == size - 3 + 9
    assert all_finite(saved_buffer(run_dir))


# --- the loop: a driver error ----------------------------------------------------------------
def test_a_driver_error_stops_the_run_naming_it_and_resume_redoes_the_trial(tmp_path):
    faulty.DRIVER["fail_in"] = 50  # trial 0 takes 40 steps: step 10 of trial 1 raises
    try:
        with pytest.raises(RuntimeError, match="motor driver: no response on the CAN bus") as info:
            cady_mbrl.train(compose_with(tmp_path / "cut", *DRIVER))
    finally:
        faulty.DRIVER["fail_in"] = None
    assert info.value.__notes__ == [f"the run in {tmp_path / 'cut'} stopped after its trial 0, which its checkpoint "
                                    "holds intact: resume=true redoes the interrupted trial 1 and goes on"]
    assert RF.load_checkpoint(tmp_path / "cut" / "checkpoint.pt")["trial"] == 0
    resumed = cady_mbrl.train(compose_with(tmp_path / "cut", *DRIVER, "resume=true"))
    uninterrupted = cady_mbrl.train(compose_with(tmp_path / "whole", *DRIVER))
    assert len(resumed["rows"]) == len(uninterrupted["rows"]) == 3
    assert scores(resumed["rows"]) == scores(uninterrupted["rows"])


# --- a MuJoCo simulation that goes unstable ----------------------------------------------------
def test_an_unstable_mujoco_step_is_cut_like_a_nonfinite_one(tmp_path, monkeypatch):
    """A corrupted velocity (1e12) trips MuJoCo's own check ("Nan, Inf or huge value in QVEL"),
    which resets the simulation: its observation is finite, the flag comes from MuJoCo's counter."""
    pytest.importorskip("mujoco")
    monkeypatch.chdir(tmp_path)  # MuJoCo appends its warning to MUJOCO_LOG.TXT in the working directory
    from torchrl_cady.envs import get_task

    task = get_task("inverted_pendulum")
    env = F.make_env(task, seed=0)
    data = env.base_env._env.unwrapped.data
    td, steps = env.reset(), []
    for t in range(8):
        if t == 3:
            data.qvel[:] = 1e12
        td["action"] = torch.zeros(1)
        step, td = env.step_and_maybe_reset(td)
        steps.append(step)
    env.close()
    batch = torch.stack(steps)
    assert batch["next", F.FAULT_KEY].flatten().tolist() == [False] * 3 + [True] + [False] * 4
    assert batch["next", "done"].flatten().tolist()[3] and torch.isfinite(batch["next", "observation"]).all()
    kept, faults = F.cut_faults(batch, task)
    assert (faults.steps, faults.variables) == ([4], [(F.UNSTABLE,)])
    assert kept.numel() == 7 and kept["next", "truncated"].flatten().tolist() == [False, False, True] + [False] * 4


# --- the library -------------------------------------------------------------------------------
NAMES = dict(state_names=["x", "v"], action_names=["u"])


def transitions():
    g = torch.Generator().manual_seed(0)
    obs, action = torch.randn(64, 2, generator=g), torch.randn(64, 1, generator=g)
    next_obs = obs + 0.1 * action
    next_obs[10, 1], action[30, 0] = math.nan, math.inf
    return TensorDict({"observation": obs, "action": action, ("next", "observation"): next_obs}, [64])


REFUSAL = (r"^2 of 64 transitions hold NaN or inf values, the first at index 10 \(next observation v\); fix the "
           r"data, or pass nonfinite='drop' to fit on the finite transitions only$")


def test_fitting_refuses_nonfinite_data_naming_index_variables_count_and_the_option():
    with pytest.raises(ValueError, match=REFUSAL):
        fit_world_model(CADYWorldModel(**NAMES), transitions(), epochs=1, progress=False)
    with pytest.raises(ValueError, match=REFUSAL):
        fit_cady(CADYWorldModel(**NAMES, structure=CausalStructure.full(**NAMES)), CADYWorldModel(**NAMES),
                 transitions(), fit=dict(epochs=1))
    with pytest.raises(ValueError, match=r"^nonfinite must be one of \('raise', 'drop'\), got 'skip'$"):
        fit_world_model(CADYWorldModel(**NAMES), transitions(), nonfinite="skip", progress=False)


def test_nonfinite_drop_fits_exactly_as_on_the_finite_transitions():
    data = transitions()
    finite = data[torch.tensor([i not in (10, 30) for i in range(64)])]

    def fitted(fit, rows, **kwargs):
        torch.manual_seed(0)
        f_c = CADYWorldModel(**NAMES, structure=CausalStructure.full(**NAMES))
        f_d = CADYWorldModel(**NAMES)
        if fit is fit_world_model:
            fit(f_d, rows, epochs=2, progress=False, generator=torch.Generator().manual_seed(1), **kwargs)
        else:
            fit(f_c, f_d, rows, fit=dict(epochs=2), estimate=dict(max_samples=20, steps=4),
                generator=torch.Generator().manual_seed(1), **kwargs)
        return f_d.state_dict()

    for fit in (fit_world_model, fit_cady):
        dropped, reference = fitted(fit, data, nonfinite="drop"), fitted(fit, finite)
        assert all(torch.equal(dropped[k], reference[k]) for k in reference if isinstance(reference[k], torch.Tensor))
