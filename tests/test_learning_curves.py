"""Smoke run of benchmarks/learning_curves.py: 1 seed, 1 trial, a tiny planner, both models."""
import csv
import json
import sys
from pathlib import Path

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCHMARKS))
import learning_curves  # noqa: E402
from recipe_cartpole import SMOKE_CADY_OVERRIDES as CADY_TINY, SMOKE_OVERRIDES as TINY  # noqa: E402


def test_learning_curves_tiny_and_resume(tmp_path):
    kwargs = dict(seeds=1, trials=1, out=str(tmp_path / "runs"), pets={"population": 30, "particles": 5},
                  overrides=TINY, cady_overrides=CADY_TINY)
    result = learning_curves.learning_curves(**kwargs, figure=tmp_path / "lc.png", csv_path=tmp_path / "lc.csv")
    assert len(result["cady_returns_mean_by_trial"]) == len(result["pets_returns_mean_by_trial"]) == 2
    assert result["cady_plan_ms"] > 0 and result["pets_plan_ms"] > 0
    assert result["pets_settings"]["particles"] == 5 and result["pets_settings"]["population"] == 30
    assert (tmp_path / "lc.png").stat().st_size > 0
    with (tmp_path / "lc.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [(r["model"], r["trial"]) for r in rows] == [("cady", "0"), ("cady", "1"), ("pets", "0"), ("pets", "1")]
    assert set(rows[0]) == {"model", "seed", "trial", "return", "plan_ms", "wall_s"}
    for model in ("cady", "pets"):
        assert (tmp_path / "runs" / model / "seed0" / "checkpoint.pt").exists()
    json.dumps({k: v for k, v in result.items() if k != "runs"})  # the JSON line serialises

    # A second call resumes the finished runs: same rows, no trial rerun.
    again = learning_curves.learning_curves(**kwargs)
    for first, second in zip(result["runs"], again["runs"]):
        assert json.dumps(first["rows"]) == json.dumps(second["rows"])  # json: NaN plan_ms of trial 0 compares equal
