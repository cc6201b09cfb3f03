"""The robustness experiments (recipes/robustness.py): reduced runs in-process, resume, their pieces and reports,
and the wheeled robot's controller and mission plot (recipes/diff_drive_tools.py)."""
import csv
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))
sys.path.insert(0, str(ROOT / "benchmarks"))
import diff_drive_tools  # noqa: E402
import robustness  # noqa: E402
import robustness_reports  # noqa: E402
import utils_robustness as R  # noqa: E402

import torchrl_cady.envs as envs  # noqa: E402
from torchrl_cady import CADYWorldModel, CausalStructure  # noqa: E402
from torchrl_cady.planners import MPPIPlanner  # noqa: E402


def config(tmp_path, experiment, *overrides):
    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "config"), version_base=None):
        return compose(config_name="robustness", overrides=[
            f"experiment={experiment}", "setting=reduced", f"out_dir={tmp_path}", f"report_dir={tmp_path / 'report'}",
            "progress=false", "device=cpu", *overrides])


def read_csv(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def cell_files(tmp_path, experiment):
    return {p.name: p.stat().st_mtime_ns for p in (tmp_path / experiment / "cells").glob("*.json")}


def test_perturbation_reduced_and_resume(tmp_path):
    result = robustness.run(config(tmp_path, "perturbation"))
    # 3 models x (nominal + 2 frozen variables + noise) x 1 rep
    assert len(result["cells"]) == 12
    for row in result["cells"]:
        # cartpole: reward 1 per step, 0 on the step that terminates
        assert 1 <= row["steps"] <= 25 and row["return"] in (row["steps"], row["steps"] - 1)
    for name in ("perturbation_cartpole.csv", "perturbation_cartpole.md", "perturbation_cartpole.png",
                 "fixed_graph_cartpole.md", "perturbation_cartpole_long.csv"):
        assert (tmp_path / "report" / name).stat().st_size > 0, name
    long = read_csv(tmp_path / "report" / "perturbation_cartpole_long.csv")
    nominal = [r for r in long if r["condition"] == "nominal"]
    assert len(nominal) == 3 and all(float(r["pd"]) == 0.0 for r in nominal)
    table = (tmp_path / "report" / "perturbation_cartpole.md").read_text()
    assert "frozen x" in table and "frozen theta" in table and "noise var 0.05" in table
    for run in ("cartpole_cady", "cartpole_pets"):  # trained once with the recipe
        assert (tmp_path / "train" / run / "checkpoint.pt").exists()

    # a rerun skips every finished cell; a missing cell is recomputed (same seeds: same result)
    before = cell_files(tmp_path, "perturbation")
    victim = sorted(before)[0]
    old = json.loads((tmp_path / "perturbation" / "cells" / victim).read_text())
    (tmp_path / "perturbation" / "cells" / victim).unlink()
    again = robustness.run(config(tmp_path, "perturbation"))
    after = cell_files(tmp_path, "perturbation")
    assert {k: v for k, v in after.items() if k != victim} == {k: v for k, v in before.items() if k != victim}
    new = json.loads((tmp_path / "perturbation" / "cells" / victim).read_text())
    assert new["return"] == old["return"] and new["steps"] == old["steps"]
    assert [r["return"] for r in again["cells"]] == [r["return"] for r in result["cells"]]


def test_intervention_reduced(tmp_path):
    result = robustness.run(config(tmp_path, "intervention"))
    assert len(result["cells"]) == 2 * 3  # 2 gain schedules x 3 models x 1 seed
    for row in result["cells"]:
        for key in ("mse_before", "mse_after_recent", "mse_after", "mse_finetuned"):
            assert math.isfinite(row[key]) and row[key] >= 0
    summary = read_csv(tmp_path / "report" / "intervention.csv")
    assert {r["model"] for r in summary} == {"cady", "pets", "pets_s"}
    assert (tmp_path / "report" / "intervention.png").stat().st_size > 0
    for kind in ("cady", "pets", "pets_s"):  # fitted once, shared with the navigation experiment
        assert (tmp_path / "diff_drive_models" / f"{kind}.pt").exists()


def test_navigation_reduced(tmp_path):
    result = robustness.run(config(tmp_path, "navigation"))
    assert len(result["cells"]) == 2 * 3  # 2 noise levels x (cady, pets, truth) x 1 rep
    for row in result["cells"]:
        assert 1 <= row["steps"] <= 40 and row["distance_m"] >= 0
        assert len(row["path"]) == row["steps"] + 1
    for name in ("navigation.csv", "navigation.md", "navigation.png", "navigation_paths.png"):
        assert (tmp_path / "report" / name).stat().st_size > 0, name


def test_mppi_with_the_true_kinematics_completes_mission1():
    """The navigation planner's settings solve the mission when the model is perfect."""
    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "config"), version_base=None):
        settings = compose(config_name="robustness").navigation.planner
    task = envs.diff_drive_mission_task("mission1")
    env = task.make_env()
    model = envs.diff_drive.DiffDriveKinematics(observe_target=True)
    planner = MPPIPlanner(model, task.reward_fn, task.termination_fn, env.action_spec, **settings)
    rollout = R.run_episode(R.with_transforms(env, planner.make_tensordict_primer()), planner, 300, seed=0)
    assert bool(rollout["next", "success"][-1]) and rollout.numel() < 200


def test_cell_store_skips_finished_cells(tmp_path):
    store = R.CellStore(tmp_path)
    calls = []
    first = store.run({"a": 1, "b": "x/y"}, lambda: calls.append(1) or {"value": 2.0})
    second = store.run({"a": 1, "b": "x/y"}, lambda: calls.append(1) or {"value": 3.0})
    assert first == second == {"a": 1, "b": "x/y", "value": 2.0} and len(calls) == 1
    assert [p.suffix for p in tmp_path.iterdir()] == [".json"]  # no temporary file left behind


def test_causal_discovery_tasks():
    import causal_discovery

    cartpole = causal_discovery.TASKS["cartpole"]
    # the cartpole f^C is exactly the preset model it always was
    names = dict(state_names=cartpole["states"], action_names=cartpole["actions"])
    torch.manual_seed(0)
    a = CADYWorldModel(cartpole["states"], cartpole["actions"], structure=CausalStructure.full(**names),
                       **cartpole["model"])
    torch.manual_seed(0)
    b = CADYWorldModel.from_preset("cartpole", cartpole["states"], cartpole["actions"],
                                   structure=CausalStructure.full(**names))
    tensors = lambda m: {k: v for k, v in m.state_dict().items() if isinstance(v, torch.Tensor)}  # noqa: E731
    assert tensors(a).keys() == tensors(b).keys()
    assert all(torch.equal(tensors(a)[k], tensors(b)[k]) for k in tensors(a))
    assert a.num_parameters() == 230
    # the wheeled robot: all five inputs reach the encoder, decoders 5-20-20-2
    task = causal_discovery.TASKS["diff_drive"]
    model = CADYWorldModel(task["states"], task["actions"], **task["model"])
    assert model.encoder_index.tolist() == [0, 1, 2, 3, 4] and task["truth"]().shape == (5, 3)


@pytest.mark.slow
def test_causal_discovery_diff_drive_recovers_the_graph(tmp_path):
    import causal_discovery

    args = causal_discovery.parse_args(["--env", "diff_drive", "--members", "1", "--out", str(tmp_path)])
    row = causal_discovery.run_seed(causal_discovery.TASKS["diff_drive"], 0, args)
    assert row["auroc"] == 1.0


def test_perturbation_report_pd_and_skipped_conditions(tmp_path):
    """PD = (x - x_ref) / |x_ref| per model; a condition cady_fixed skipped reads 'not run'."""
    cells = [("cady", "nominal", 200.0), ("cady", "frozen_2", 150.0), ("cady", "noise", 190.0),
             ("cady_fixed", "nominal", 180.0), ("cady_fixed", "noise", 171.0),
             ("pets", "nominal", -100.0), ("pets", "frozen_2", -120.0), ("pets", "noise", -100.0)]
    rows = [dict(task="cartpole", model=m, condition=c, rep=0, steps=1, variable="theta" if c == "frozen_2" else "",
                 **{"return": x}) for m, c, x in cells]
    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "config"), version_base=None):
        cfg = compose(config_name="robustness", overrides=[f"report_dir={tmp_path}"])
    out = robustness_reports.perturbation_report(rows, cfg)
    pd = {(r["model"], r["condition"]): r["pd"] for r in out["rows"]}
    assert pd["cady", "frozen_2"] == pytest.approx(-0.25) and pd["cady", "noise"] == pytest.approx(-0.05)
    assert pd["pets", "frozen_2"] == pytest.approx(-0.2)  # a negative reference: worse is still negative
    assert math.isnan(pd["cady_fixed", "frozen_2"])
    frozen_line = next(line for line in out["table"] if line["condition"] == "frozen theta")
    assert frozen_line["cady_fixed"] == "not run"
    # nominal, noise, then both pooled: (180 + 171) / 2 against (200 + 190) / 2
    assert [a["fixed vs distribution"] for a in out["ablation"]] == ["-10.0%", "-10.0%", "-10.0%"]


def test_every_fit_of_the_robustness_recipe_keeps_the_papers_constant_rate():
    """Its tables (docs/results.md) predate ``fit_world_model``'s decaying default: the models'
    fits and the intervention's fine-tuning name the constant rate, so they run as measured."""
    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "config"), version_base=None):
        cfg = compose(config_name="robustness")
    fits = {**{f"diff_drive.fit.{k}": v for k, v in cfg.diff_drive.fit.items()},
            "intervention.finetune": cfg.intervention.finetune}
    assert {name: fit.get("lr_schedule") for name, fit in fits.items()} == {name: "constant" for name in fits}


def test_pure_pursuit_reaches_waypoints_and_gains_change_the_motion():
    mission = envs.diff_drive.random_mission(3, waypoints=5, arena=3.0, min_gap=1.0, reach_radius=0.3, max_steps=400)
    quiet = dict(speed=0.7, turn_gain=1.5, noise=[0.0, 0.0], random_prob=0.0)
    env = envs.diff_drive.make_mission_env(mission)
    env.set_seed(0)
    rollout = env.rollout(400, diff_drive_tools.PurePursuit(**quiet, seed=0), break_when_any_done=True)
    assert bool(rollout["next", "success"][-1])
    # under a gain of 0.5 on v the same commands move the robot half as far per step
    from torchrl.envs import TransformedEnv

    env = TransformedEnv(envs.diff_drive.make_mission_env(mission), envs.ControlGain([0.5, 1.0], start_step=0))
    env.set_seed(0)
    slow = env.rollout(5, diff_drive_tools.PurePursuit(**quiet, seed=0), break_when_any_done=True)
    step = (slow["next", "observation"] - slow["observation"])[:, :2].norm(dim=-1)
    torch.testing.assert_close(step, 0.05 * slow["action"][:, 0].clamp(-1, 1).abs())


def test_plot_mission_writes_a_png_and_refuses_a_flat_path(tmp_path):
    env = envs.diff_drive.make_mission_env("mission2")
    env.set_seed(0)
    controller = diff_drive_tools.PurePursuit(speed=0.7, turn_gain=1.5, noise=[0.0, 0.0], random_prob=0.0, seed=0)
    states = env.rollout(50, controller)["next", "observation"]
    out = diff_drive_tools.plot_mission(states, "mission2", tmp_path / "plots" / "mission2.png")
    assert out.exists() and out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match=r"shape \[T, 2\]"):
        diff_drive_tools.plot_mission(np.zeros(5), "mission1", tmp_path / "bad.png")
