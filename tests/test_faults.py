"""benchmarks/faults.py --smoke: the fault cases that need no training run, row by row."""
import io
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import faults  # noqa: E402


def test_every_bullet_of_the_issue_has_cases_and_the_full_table_is_large_enough():
    assert len(faults.CASES) >= 25 and len({c.name for c in faults.CASES}) == len(faults.CASES)
    for smoke in (True, False):
        assert {c.bullet for c in faults.CASES if c.smoke or not smoke} == set(range(1, 9))


def test_smoke_cases_give_their_outcome(tmp_path):
    out = io.StringIO()
    rows, summary = faults.run_cases(True, tmp_path, out=out)
    expected = {c.name: c.kind for c in faults.CASES if c.smoke}
    assert [r["case"] for r in rows] == list(expected)
    wrong = [(r["case"], r["result"], r["outcome"]) for r in rows if r["result"] != expected[r["case"]]]
    assert wrong == []
    assert summary == {"cases": len(rows), "clear_error": sum(k == "clear_error" for k in expected.values()),
                       "recovered": sum(k == "recovered" for k in expected.values()), "silent": 0, "data_lost": 0}
    assert summary["cases"] >= 25
    lines = out.getvalue().strip().splitlines()
    assert json.loads(lines[-1]) == summary and len(lines) == len(rows) + 2  # header, rows, JSON
