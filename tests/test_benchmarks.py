"""Every script in benchmarks/ runs in its ``--smoke`` mode, as a user runs it.

Each smoke run is a subprocess of this interpreter (the project's venv) from the repository root,
with wandb offline: it must exit 0, end its output with one JSON line holding the script's
documented keys with finite numbers, write its files under the temporary ``--out`` given, and
leave the committed results in docs/ untouched.
"""
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
MODEL_KEYS = ("params", "matmul_flops", "matmul_flops_reference", "matmul_flops_fused", "macs", "ops", "paper_rule")
COMPUTE_KEYS = [f"{robot}.{model}.{key}" for robot in ("cartpole", "pusher", "diff_drive")
                for model in ("cady", "pets_ts1", "pets_all") for key in MODEL_KEYS]


def compute_figures(result, out):
    cartpole = result["cartpole"]
    assert cartpole["cady"]["params"] == 230 and cartpole["pets_all"]["params"] == 416_048
    assert cartpole["cady"]["matmul_flops_reference"] == 2 * cartpole["cady"]["macs"] == 362


def floors_ordered(result, out):
    assert 0 < result["pusher_floor_ms"] < result["pusher_activation_floor_ms"]


def heatmap_written(result, out):
    assert (out / "cartpole_seed0.png").stat().st_size > 0


def figure_and_csv_written(result, out):
    assert (out / "learning_curves.png").stat().st_size > 0
    assert (out / "learning_curves.csv").read_text().startswith("model,seed,trial,return,plan_ms,wall_s")
    assert (out / "cady" / "seed0" / "metrics.json").exists() and (out / "pets" / "seed0" / "metrics.json").exists()


def run_folder_written(result, out):
    assert len(json.loads((out / "seed0" / "metrics.json").read_text())) == 2  # trial 0 + 1 planner trial


def cady_run_written(result, out):
    run_folder_written(result, out)
    trials = result["auroc_identifiable_trials"]  # one seed, one planner trial: that trial's AUROC
    assert trials["of"] == 1 and trials["mean"] == result["auroc_identifiable_final"][0]
    assert trials["at_1"] == int(trials["mean"] == 1.0)


def terms_add_up(result, out):
    for total, near, dist, control in zip(result["returns"], *(result["terms"][t] for t in ("near", "dist", "control"))):
        assert abs(total - (near + dist + control)) < 1e-3  # the env's reward is the three terms
    assert result["settings"]["population"] == 16
    saved = torch.load(out / "episode_1000000.pt", weights_only=True)
    assert saved["action"].shape == (5, 7) and saved["next"]["observation"].shape == (5, 23)
    assert saved["next"]["reward"].sum().item() == pytest.approx(result["returns"][0], abs=1e-4)


def pets_run_written(result, out):
    run_folder_written(result, out)
    assert result["auroc_final"] == [None] and result["auroc_identifiable_final"] == [None]  # PETS: no structure
    assert result["auroc_identifiable_trials"] is None


def adaptation_figure_written(result, out):
    assert (out / "adaptation_episode.png").stat().st_size > 0
    assert set(result["recovery"]) == {f"{c}.{m}" for c in ("frozen_x_dot", "frozen_theta_dot", "force_halved",
                                                           "force_reversed")
                                       for m in ("none", "finetune", "pets_finetune", "reestimate")}


def plot_written(result, out):
    assert (out / "runs.png").stat().st_size > 0
    assert len(result["returns_median_by_trial"]) == 3


# script: (arguments after --smoke, keys of the last JSON line (dotted = nested), further check)
SMOKES = {
    "compute.py": ([], [*COMPUTE_KEYS, "timing_ms_1thread.cady", "timing_batch"], compute_figures),
    "planning.py": ([], ["ours_cem_ms", "torchrl_cem_ms", "speedup", "ours_mppi_ms", "batch32_ms_per_env",
                         "ours_cem_cpu_ms", "pusher_ours_cpu_ms", "pusher_torchrl_cpu_ms", "pusher_speedup",
                         "pusher_floor_ms", "pusher_activation_floor_ms", "pusher_particles_cpu_ms",
                         "pusher_members_cpu_ms", "pusher_members_ratio", "device",
                         "batched_envs.1.actions_per_s_per_env", "batched_envs.32.ms_per_call"], floors_ordered),
    "causal_discovery.py": (["--out", "{out}"], ["env", "members", "auroc_median", "auroc_identifiable_min",
                                                 "weak_edges_p", "shd_median", "seconds"], heatmap_written),
    "recipe_cartpole.py": (["--out", "{out}"], ["returns_median_by_trial", "auroc_final", "auroc_identifiable_final", "min_after_first_200",
                                                "wall_s_median", "falls_after_first_200", "auroc_identifiable_trials.mean"],
                           cady_run_written),
    "learning_curves.py": (["--out", "{out}"], [
        "cady_returns_mean_by_trial", "pets_returns_mean_by_trial", "cady_returns_min_by_trial",
        "pets_returns_min_by_trial", "first_mean_200", "cady_plan_ms", "pets_plan_ms", "plan_cpu_ms_isolated.cady",
        "plan_cpu_ms_isolated.pets", "plan_cpu_ms_isolated.pets_full", "cady_settings", "pets_settings", "run_wall_s",
        "wall_s", "seeds", "trials", "device"], figure_and_csv_written),
    "structure_quality.py": (["both", "--estimators", "paper", "noise_floor", "shadow"],
                             ["part", "rows", "gap_ratio_max", "nonedge_p_max", "ident_p_min", "seconds"],
                             None),
    "fitting.py": ([], ["threads", *(f"{m}.{k}" for m in ("cartpole_cady", "pusher_cady", "cartpole_pets_s")
                                     for k in ("fused_ms", "default_ms", "speedup"))], None),
    "pusher_ceiling.py": (["--save", "{out}"], ["returns", "mean_return", "zero_action_returns", "terms.near", "terms.dist",
                               "terms.control", "object_goal_start", "object_goal_end", "ms_per_action", "seconds"],
                          terms_add_up),
    "adaptation.py": (["--out", "{out}"], ["false_alarms_per_1000.cady", "false_alarms_per_1000.pets",
                                          "detection_delay_median", "recovery", "compute", "frozen_p", "seconds"],
                      adaptation_figure_written),
    "plot_runs.py": (["--out", "{out}/runs.png", "--target", "20"], ["returns_median_by_trial", "window_mean", "trial_s",
                                                   "plan_ms_median"], plot_written),
}


def correlations(result, out):
    assert result["part"] == "agreement" and result["gap_ratio_max"] is None
    assert -1.0 <= result["agreement_ident_min"] <= 1.0 and -1.0 <= result["agreement_nonedge_max"] <= 1.0


def strengths(result, out):
    assert result["part"] == "strength" and result["ident_p_min"] is None
    assert 0.0 < result["strength_ident_min"] <= 1.0  # over the strongest parent of the same output
    assert result["strength_dynamics_error_max"] == 0.0  # the dynamics measured are the data's


def off_cpu(result, out):
    assert result["device"] == "meta" and "torchrl_cem_ms" not in result and "pusher_ours_cpu_ms" not in result


#: further smoke runs of a script with other arguments: name -> (script, arguments, keys, check)
VARIANTS = {
    # the non-CPU path of planning.py (no torchrl planner, no CPU floor, wall times), on meta tensors
    "planning.py --device meta": ("planning.py", ["--device", "meta"],
                                  ["ours_cem_ms", "ours_mppi_ms", "batched_envs.4.ms_per_call", "device",
                                   "pusher_ours_ms"],
                                  off_cpu),
    # refit agreement of f^C's attributions: correlations, so within [-1, 1]
    "structure_quality.py agreement": ("structure_quality.py", ["agreement", "--refits", "2"],
                                       ["part", "agreement_ident_min", "agreement_nonedge_max"], correlations),
    # the shadow estimator's f^C: built over the shadow names and fitted on shadowed transitions
    "causal_discovery.py --estimator shadow": ("causal_discovery.py", ["--out", "{out}", "--estimator", "shadow"],
                                               ["auroc_median", "auroc_identifiable_min", "weak_edges_p"], heatmap_written),
    # the true dynamics' edge strengths: no model fitted
    "structure_quality.py strength": ("structure_quality.py", ["strength"],
                                      ["part", "strength_ident_min", "strength_dynamics_error_max"], strengths),
    # PETS through the same benchmark: no structure, so its AUROC figures are null
    "recipe_cartpole.py model=pets": ("recipe_cartpole.py", ["--out", "{out}", "model=pets", "model.preset=pets_s"],
                                      ["returns_median_by_trial", "auroc_final", "min_after_first_200",
                                       "falls_after_first_200"], pets_run_written),
}
CASES = {**{script: (script, *entry) for script, entry in SMOKES.items()}, **VARIANTS}


def numbers(value, path=""):
    """``(path, number)`` of every number inside a JSON value."""
    if isinstance(value, dict):
        for key, item in value.items():
            yield from numbers(item, f"{path}.{key}")
    elif isinstance(value, list):
        for k, item in enumerate(value):
            yield from numbers(item, f"{path}[{k}]")
    elif isinstance(value, (int, float)) and not isinstance(value, bool):
        yield path, value


def snapshot(folder: Path) -> dict:
    return {p: (p.stat().st_mtime_ns, p.stat().st_size) for p in folder.rglob("*") if p.is_file()}


#: files of benchmarks/ tested in a file of their own: helper modules the benchmarks import,
#: pusher_runs.py, which reads a Pusher run's folder (tests/test_recipes.py trains a tiny one), the
#: result records and the page built from them
HELPERS = {"seed_stats.py": "tests/test_seed_stats.py", "pusher_runs.py": "tests/test_recipes.py",
           "tasks.py": "tests/test_tasks_benchmark.py", "grid.py": "tests/test_grid.py",
           "records.py": "tests/test_results_summary.py", "summary.py": "tests/test_results_summary.py"}


def test_every_benchmark_has_a_smoke_test():
    assert sorted(p.name for p in (ROOT / "benchmarks").glob("*.py")) == sorted([*SMOKES, *HELPERS])
    assert all((ROOT / test).exists() for test in HELPERS.values())


@pytest.mark.parametrize("case", list(CASES))
def test_benchmark_smoke(case, tmp_path):
    script, arguments, keys, check = CASES[case]
    out = tmp_path / "out"
    env = {**os.environ, "WANDB_MODE": "offline", "WANDB_SILENT": "true"}
    before = snapshot(ROOT / "docs")
    proc = subprocess.run(
        [sys.executable, f"benchmarks/{script}", "--smoke", *(a.format(out=out) for a in arguments)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=180,
    )
    assert proc.returncode == 0, f"{script} --smoke failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}"
    lines = proc.stdout.strip().splitlines()
    assert len(lines) > 1, "no table before the JSON line"
    result = json.loads(lines[-1])
    for key in keys:
        value = result
        for part in key.split("."):
            assert isinstance(value, dict) and part in value, f"{script}: JSON lacks {key!r}"
            value = value[part]
    found = list(numbers(result))
    assert found, f"{script}: no number in the JSON line"
    for path, number in found:
        assert math.isfinite(number), f"{script}: {path} = {number}"
    assert snapshot(ROOT / "docs") == before, f"{script} --smoke changed files under docs/"
    if check is not None:
        check(result, out)


def test_plot_runs_summarises_labelled_runs_per_group(tmp_path):
    """``LABEL=FOLDER`` runs are grouped: every JSON figure per label, exact medians and windows."""
    returns = {("a", 0): [1.0, 2.0, 4.0], ("a", 1): [1.0, 4.0, 8.0], ("b", 0): [1.0, 0.0, 2.0]}
    folders = []
    for (label, seed), values in returns.items():
        run = tmp_path / label / f"seed{seed}"
        run.mkdir(parents=True)
        rows = [{"train/return": v, "time/trial_s": 1.0, "time/plan_ms_per_action": 5.0 + seed} for v in values]
        (run / "metrics.json").write_text(json.dumps(rows))
        folders.append(f"{label}={run}")
    proc = subprocess.run([sys.executable, "benchmarks/plot_runs.py", *folders, "--out", str(tmp_path / "p.png"),
                           "--window", "1", "2"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["returns_median_by_trial"] == {"a": [1.0, 3.0, 6.0], "b": [1.0, 0.0, 2.0]}
    assert result["window_mean"] == {"a": {"seed0": 3.0, "seed1": 6.0}, "b": {"seed0": 1.0}}
    assert result["plan_ms_median"] == {"a": {"seed0": 5.0, "seed1": 6.0}, "b": {"seed0": 5.0}}
    assert (tmp_path / "p.png").stat().st_size > 0


def test_cartpole_box_is_cartpole_on_uncorrelated_states():
    """``structure_quality.py``'s ``cartpole_box``: Cartpole's graph and dynamics exactly, on states
    inside the box whose velocities, unlike an episode's, are uncorrelated; its weak edge
    theta -> d x_dot is stronger there than on the env's random-action episodes."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import structure_quality as sq
    from torchrl_cady.envs.cartpole import cartpole_dynamics

    box, episodes = sq.System("cartpole_box"), sq.System("cartpole")
    assert torch.equal(box.truth, episodes.truth) and box.weak == episodes.weak and box.names == episodes.names
    data = box.data(2000, 0)
    obs, action = data["observation"], data["action"]
    assert torch.equal(data["next", "observation"], cartpole_dynamics(obs, action))
    assert bool((obs.abs() <= torch.tensor(sq.CARTPOLE_BOX)).all()) and bool((action.abs() <= 1).all())
    assert torch.equal(box.data(2000, 0)["observation"], obs)  # seeded
    assert abs(torch.corrcoef(obs[:, [1, 3]].T)[0, 1]) < 0.1
    assert torch.corrcoef(episodes.data(2000, 0)["observation"][:, [1, 3]].T)[0, 1] < -0.8

    class Args:
        transitions = 2000

    strength = {name: next(e["relative"] for e in sq.run_strength(system, 0, Args)[0]["edges"]
                           if e["edge"] == "theta -> d x_dot") for name, system in (("box", box), ("episodes", episodes))}
    assert strength["episodes"] < strength["box"] < 0.05  # 0.0093 and 0.0137 on seed 0: weak in both
