"""``benchmarks/grid.py``: the evidence grid's smoke (every task and model through Ray on loopback,
records written and read back, a rerun that runs nothing), and its arithmetic on known cells."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / "benchmarks"), str(ROOT / "recipes")]
import grid  # noqa: E402
import records  # noqa: E402
from local_ray import loopback_only, rerun  # noqa: E402


def cell(model, seed, name, returns=None, **extra):
    row = {"task": "cartpole", "model": model, "seed": seed, "cell": name, "code_version": "abc1234",
           "date": "2026-12-25", "settings_digest": "x", "defaults": {"cartpole:trials": 10}}
    if returns is not None:
        row["returns"] = returns
    return {**row, **extra}


def test_degradations_and_claims_from_known_cells():
    cells = [cell("cady", 0, "train", score=200.0, eval_returns=[200.0], cost={}),
             cell("pets", 0, "train", score=150.0, eval_returns=[150.0], cost={})]
    for seed in (0, 1, 2):
        cells += [cell("cady", seed, "nominal", [200.0, 200.0]), cell("cady", seed, "frozen_1", [100.0, 140.0 + seed]),
                  cell("cady_fixed", seed, "nominal", [190.0, 190.0]), cell("pets", seed, "nominal", [100.0]),
                  cell("pets", seed, "frozen_1", [25.0])]
    built = {(r["family"], r["model"], r["condition"]): r for r in grid.records_from_cells(cells)}
    for r in built.values():
        records.validate(r)
    assert built["task_return", "cady", None]["values"] == {"0": 200.0}
    frozen = built["robustness", "cady", "frozen:x_dot"]  # observation index 1 is x_dot
    # 100 (mean(100, 140 + seed) - 200) / 200
    assert frozen["values"] == {"0": pytest.approx(-40.0), "1": pytest.approx(-39.75), "2": pytest.approx(-39.5)}
    assert built["robustness", "cady", "frozen"]["values"] == frozen["values"]  # the mean over one variable
    assert frozen["episodes"]["2"] == [100.0, 142.0]
    assert frozen["reference"] == "robustness/cartpole/cady__nominal.json"
    assert frozen["depends_on"] == {"cartpole:trials": 10}
    assert built["robustness", "pets", "frozen:x_dot"]["values"]["0"] == pytest.approx(-75.0)
    assert built["robustness", "cady_fixed", "fixed_graph"]["values"] == {"0": -5.0, "1": -5.0, "2": -5.0}
    assert built["robustness", "pets", "frozen:x_dot"]["reduction"].startswith("PETS planner")

    rows = {r["claim"]: r for r in grid.claims(list(built.values()))}
    frozen_claim = rows["frozen sensor, Cartpole"]  # CADY -39.75% on average, PETS -75%: +35.25 points
    assert frozen_claim["effect"] == pytest.approx(35.25) and frozen_claim["verdict"] == "holds"
    assert 35.0 - 1e-9 <= frozen_claim["low"] <= 35.25 <= frozen_claim["high"] <= 35.5 + 1e-9
    fixed = rows["fixed graph, Cartpole"]  # 190 against 200 on every seed: a 5% loss
    assert fixed["effect"] == pytest.approx(-5.0) and fixed["verdict"] == "holds"
    assert "effect" not in rows["frozen sensor, Pusher"]
    table = grid.claims_markdown(list(rows.values()))
    assert "| frozen sensor, Pusher | CADY's degradation 6.1 points lower than PETS's | missing |" in table


def test_verdicts_follow_the_interval():
    assert grid.verdict(0.1, 2.0, 3) == "holds"
    assert grid.verdict(-2.0, -0.1, 3) == "does not hold"
    assert grid.verdict(-1.0, 1.0, 3) == "inconclusive at 3 seeds"
    mean, low, high = grid.difference_ci([1.0, 2.0, 3.0], [0.0, 0.0, 0.0])
    assert mean == 2.0 and 1.0 <= low <= 2.0 <= high <= 3.0
    assert grid.difference_ci([1.0], [0.0]) == (1.0, 1.0, 1.0)


def test_expected_cost_from_a_measured_seed(tmp_path):
    store = grid.Cells(tmp_path / "cells")
    unit = grid.Unit("cartpole", "cady", 0)
    settings = grid.train_settings(unit, smoke=False)
    store.write(unit, "train", settings, {"score": 200.0, "eval_returns": [200.0],
                                          "cost": {"trial_s": [1.0, 10.0, 20.0], "plan_ms_per_action": 10.0}})
    # seed 0 done: only its robustness cells remain, 130 episodes x 200 steps x 10 ms (cady) and the
    # same for cady_fixed; seed 1 also trains (31 s, measured on seed 0)
    episodes = sum(grid.conditions("cartpole", smoke=False).values())
    assert episodes == 10 + 4 * 5 + 20
    assert grid.expected_cost(unit, store, tmp_path / "runs", False, {}) == pytest.approx(2 * episodes * 200 * 0.01)
    other = grid.Unit("cartpole", "cady", 1)
    assert grid.expected_cost(other, store, tmp_path / "runs", False, {}) == pytest.approx(31.0 + 2 * episodes * 2.0)


def test_a_cell_written_with_other_settings_is_not_done(tmp_path):
    store = grid.Cells(tmp_path)
    unit = grid.Unit("cartpole", "full", 2)
    store.write(unit, "train", {"overrides": ["a=1"]}, {"score": 1.0})
    assert store.done(unit, "train", {"overrides": ["a=1"]})["score"] == 1.0
    assert store.done(unit, "train", {"overrides": ["a=2"]}) is None


@pytest.mark.slow
def test_smoke_every_task_and_model_then_a_rerun_runs_nothing(tmp_path, capsys):
    if not loopback_only():  # Ray was imported without the switch (tests/local_ray.py)
        done = rerun(f"{__file__}::test_smoke_every_task_and_model_then_a_rerun_runs_nothing", tmp_path / "inner")
        assert done.returncode == 0 and "1 passed" in done.stdout, done.stdout[-4000:] + done.stderr[-2000:]
        return
    folders = ["--runs", str(tmp_path / "runs"), "--data", str(tmp_path / "cells"),
               "--records-root", str(tmp_path / "records"), "--claims", str(tmp_path / "claims.md")]
    first = grid.main(["--smoke", "--jobs", "2", *folders])
    assert first["smoke"] == "ok" and first["failed"] == [] and first["missing"] == {}
    assert first["units_run"] == 6 * 3 + 1  # six plannable tasks x cady, full, pets; the interventions
    loaded = records.load_records(tmp_path / "records")
    assert {r["task"] for r in loaded if r["family"] == "task_return"} == set(grid.T.plannable_tasks())
    assert {r["model"] for r in loaded if r["family"] == "robustness"} == {"cady", "cady_fixed", "full", "pets"}
    snapshot = {p: p.read_text() for p in (tmp_path / "records").rglob("*.json")}
    claims = (tmp_path / "claims.md").read_text()
    assert "frozen sensor, Cartpole" in claims and "fixed graph, Pusher" in claims

    second = grid.main(["--smoke", "--jobs", "2", *folders])
    assert second["units_run"] == 0 and second["cells_done"] == first["cells_done"]
    assert {p: p.read_text() for p in (tmp_path / "records").rglob("*.json")} == snapshot
    plan = grid.main(["--smoke", "--plan", *folders])
    assert plan["missing_units"] == 0 and plan["expected_s"] == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["missing_units"] == 0
