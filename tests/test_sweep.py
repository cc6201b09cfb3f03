"""The sweep recipe on a real local Ray bound to 127.0.0.1: aggregate, retries, failure, resume."""
import csv
import doctest
import json
import os
import sys
from pathlib import Path

import pytest
import ray
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

RECIPES = Path(__file__).resolve().parents[1] / "recipes"
sys.path.insert(0, str(RECIPES))
import sweep  # noqa: E402
from local_ray import loopback_only, rerun  # noqa: E402

TINY_RUN = [
    "trials=1", "task.random_steps=60", "task.max_steps=25", "planner.population=40", "planner.horizon=5",
    "planner.iterations=2", "model.ig_samples=200", "model.ig_steps=8", "logger.backend=none",
]
FAILING = "fit.epochs-2/seed1"


def sweep_config(sweep_dir, *overrides):
    """2 configurations (fit.epochs 1 and 2) x 2 seeds of tiny Cartpole CADY runs."""
    quoted = ",".join(f'"{o}"' for o in TINY_RUN)
    with initialize_config_dir(config_dir=str(RECIPES / "config"), version_base=None):
        return compose(config_name="sweep", overrides=[
            f"sweep_dir={sweep_dir}", "~grid.model", "+grid.fit.epochs=[1,2]", "seeds=[0,1]",
            f"overrides=[{quoted}]", "max_retries=1", "ray.num_cpus=2", *overrides])


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def seeds_by_config(rows):
    out = {}
    for row in rows:
        out.setdefault(row["config"], set()).add(int(row["seed"]))
    return out


def test_docstring_examples():
    assert doctest.testmod(sweep).failed == 0  # recipes/ is outside pytest's doctest paths


def test_grid_points_and_folder_names():
    points = sweep.grid_points({"model": ["cady", "pets"], "fit": {"epochs": [8, 16]}, "resume": False})
    assert points[0] == ["model=cady", "fit.epochs=8", "resume=false"] and len(points) == 4
    assert sweep.slug(points[-1]) == "model-pets_fit.epochs-16_resume-false"
    assert sweep.slug([]) == "default"


def test_a_folder_with_other_settings_is_refused(tmp_path):
    runs = sweep.plan_runs(sweep_config(tmp_path))
    assert [r.name for r in runs] == ["fit.epochs-1/seed0", "fit.epochs-1/seed1", "fit.epochs-2/seed0", FAILING]
    assert runs[0].run_dir == tmp_path / "fit.epochs-1" / "seed0" and runs[0].config["fit"]["epochs"] == 1
    runs[0].run_dir.mkdir(parents=True)
    (runs[0].run_dir / "config.yaml").write_text(OmegaConf.to_yaml({**runs[0].config, "resume": True}))
    sweep.check_same_settings(runs[0])  # resume differs between attempts: not a setting
    before_the_key = {**runs[0].config, "planner": {k: v for k, v in runs[0].config["planner"].items()
                                                    if k != "noise_correlation"}}
    (runs[0].run_dir / "config.yaml").write_text(OmegaConf.to_yaml(before_the_key))
    sweep.check_same_settings(runs[0])  # a run from before a key: the schema's default stands for it
    (runs[0].run_dir / "config.yaml").write_text(OmegaConf.to_yaml({**runs[0].config, "trials": 5}))
    with pytest.raises(ValueError, match="other settings"):
        sweep.check_same_settings(runs[0])


@pytest.mark.parametrize("niceness", [-1, 20, 1.5, "0", True])
def test_a_worker_niceness_outside_0_to_19_is_refused_before_ray_starts(niceness):
    with pytest.raises(ValueError, match="worker_niceness"):
        with sweep.ray_session(num_cpus=1, worker_niceness=niceness):
            pass
    assert not ray.is_initialized()


def test_a_local_ray_is_refused_where_ray_was_imported_without_the_switch():
    if loopback_only():
        pytest.skip("this process imported Ray with the switch set")
    with pytest.raises(RuntimeError, match="RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 in the environment before Ray is imported"):
        with sweep.ray_session(num_cpus=1):
            pass
    assert not ray.is_initialized()


def test_sweep_on_local_ray_retries_fails_and_resumes(tmp_path):
    if not loopback_only():  # Ray was imported without the switch (tests/local_ray.py)
        done = rerun(f"{__file__}::test_sweep_on_local_ray_retries_fails_and_resumes", tmp_path / "inner")
        assert done.returncode == 0 and "1 passed" in done.stdout, done.stdout[-4000:] + done.stderr[-2000:]
        return
    with sweep.ray_session(num_cpus=2):
        assert [n["NodeManagerAddress"] for n in ray.nodes()] == ["127.0.0.1"]
        assert ray.get_runtime_context().gcs_address.startswith("127.0.0.1:")
        assert ray.get(ray.remote(lambda: os.nice(0)).remote()) == 0  # not Ray's 15: busy machines starve those
        first = sweep.run_sweep(sweep_config(tmp_path, f"fail_on_purpose={FAILING}"))
        assert (first["runs"], first["completed"], first["skipped"], first["failed"]) == (4, 3, 0, 1)
        [failure] = first["failures"]
        assert failure["run"] == FAILING and failure["attempts"] == 2  # 1 + max_retries
        assert failure["error"].startswith("RuntimeError") and "fails on purpose" in failure["error"]
        failed_dir = tmp_path / FAILING
        attempts = json.loads((failed_dir / "attempts.json").read_text())
        assert [a["attempt"] for a in attempts] == [1, 2] and all("fails on purpose" in a["error"] for a in attempts)
        assert not (failed_dir / "done.json").exists() and not (failed_dir / "metrics.json").exists()

        rows = read_csv(tmp_path / "metrics.csv")
        assert len(rows) == 3 * 2  # 3 finished runs x (random trial 0 + 1 planner trial)
        assert seeds_by_config(rows) == {"fit.epochs-1": {0, 1}, "fit.epochs-2": {0}}
        assert (tmp_path / "returns.png").stat().st_size > 0
        assert json.loads((tmp_path / "sweep.json").read_text())["failed"] == 1
        intact = {}
        for name in ("fit.epochs-1/seed0", "fit.epochs-1/seed1", "fit.epochs-2/seed0"):
            run_dir = tmp_path / name
            assert len(json.loads((run_dir / "metrics.json").read_text())) == 2
            assert len(json.loads((run_dir / "attempts.json").read_text())) == 1
            intact[name] = (run_dir / "done.json").read_text(), (run_dir / "checkpoint.pt").stat().st_mtime_ns

        second = sweep.run_sweep(sweep_config(tmp_path))  # the same sweep, no failure this time
        assert (second["completed"], second["skipped"], second["failed"]) == (1, 3, 0)
        assert second["outcome"][FAILING] == {"status": "completed", "attempts": 1,
                                              "wall_s": second["outcome"][FAILING]["wall_s"]}
        for name, before in intact.items():  # skipped runs are untouched
            assert ((tmp_path / name / "done.json").read_text(), (tmp_path / name / "checkpoint.pt").stat().st_mtime_ns) == before
    assert not ray.is_initialized()

    rows = read_csv(tmp_path / "metrics.csv")
    assert len(rows) == 4 * 2 and seeds_by_config(rows) == {"fit.epochs-1": {0, 1}, "fit.epochs-2": {0, 1}}
    third = sweep.run_sweep(sweep_config(tmp_path))  # everything done: Ray is not even started
    assert (third["completed"], third["skipped"], third["failed"]) == (0, 4, 0) and not ray.is_initialized()
    assert set(third["final_return"]) == {"fit.epochs-1", "fit.epochs-2"}
    assert all(s["seeds"] == 2 for s in third["final_return"].values())
