"""The result records (benchmarks/records.py) and the page built from them (benchmarks/summary.py)."""
import json

import pytest

import records


def record(**changes) -> dict:
    base = {
        "family": "task_return", "task": "cartpole", "model": "cady", "condition": None,
        "metric": "eval return", "higher_is_better": True, "values": {"0": 200.0, "1": 180.0},
        "overrides": [], "depends_on": {"library:fit_world_model.lr_schedule": "cosine",
                                        "cartpole:model.mask_mode": "expected"},
        "code_version": "c405b65", "date": "2026-12-25", "command": "bash scripts/main.sh", "page": "tasks.md",
    }
    return {**base, **changes}


def test_write_record_round_trips_sorted_with_a_trailing_newline(tmp_path):
    path = records.write_record(record(condition="frozen:x_dot"), root=tmp_path)
    assert path == tmp_path / "task_return" / "cartpole" / "cady__frozen-x_dot.json"
    text = path.read_text()
    assert text.endswith("}\n") and text == json.dumps(json.loads(text), sort_keys=True, indent=1) + "\n"
    assert records.load_records(tmp_path) == [record(condition="frozen:x_dot")]
    assert not list(tmp_path.rglob("*.tmp"))


@pytest.mark.parametrize("changes, message", [
    ({"family": "returns"}, "'family' must be one of"),
    ({"values": {}}, "'values' needs at least one seed"),
    ({"values": {"0": float("nan")}}, "seed 0 must be a finite number"),
    ({"values": {"s0": 1.0}}, "seed keys are digit strings"),
    ({"higher_is_better": 1}, "'higher_is_better' must be bool"),
    ({"task": "Cart Pole"}, "'task' must match"),
    ({"date": "25/12/2026"}, "'date' must be YYYY-MM-DD"),
    ({"depends_on": {"mask_mode": "expected"}}, "is not '<source>:<key>'"),
    ({"page": "/docs/tasks"}, "'page' is a docs page"),
    ({"colour": "red"}, "unknown field(s) ['colour']"),
    ({"episodes": {"0": []}}, "seed 0 must be a non-empty list"),
])
def test_write_record_names_the_bad_field(tmp_path, changes, message):
    with pytest.raises(records.RecordError) as error:
        records.write_record(record(**changes), root=tmp_path)
    assert message in str(error.value)
    assert not list(tmp_path.rglob("*"))


def test_write_record_names_a_missing_field(tmp_path):
    bad = record()
    del bad["command"]
    with pytest.raises(records.RecordError, match="lacks the required field 'command'"):
        records.write_record(bad, root=tmp_path)


def test_load_records_refuses_a_record_at_the_wrong_path(tmp_path):
    path = records.write_record(record(), root=tmp_path)
    path.rename(path.with_name("pets.json"))
    with pytest.raises(records.RecordError, match="its fields place it at task_return/cartpole/cady.json"):
        records.load_records(tmp_path)


def test_is_stale_names_exactly_the_defaults_that_changed():
    fresh = record()
    assert records.is_stale(fresh) == [] and records.stale_note(fresh) is None
    old = record(depends_on={"library:fit_world_model.lr_schedule": "constant", "cartpole:model.mask_mode": "expected",
                             "cartpole:fit.patience": 1, "library:CEMPlanner.population": 500,
                             "cartpole:model.mask_mode_of_old": "sample"})
    assert records.is_stale(old) == ["library:fit_world_model.lr_schedule", "cartpole:model.mask_mode_of_old"]
    assert records.stale_note(old) == ("STALE (library:fit_world_model.lr_schedule was constant, now cosine; "
                                       "cartpole:model.mask_mode_of_old was sample, now absent)")


def test_mean_ci_exact_cases_and_a_fixed_seed():
    assert records.mean_ci([7.5]) == (7.5, 7.5, 7.5)
    assert records.mean_ci([200.0] * 5) == (200.0, 200.0, 200.0)
    values = [27.7, 200.0, 150.0, 90.0, 200.0]
    first = records.mean_ci(values, seed=3)
    assert first == records.mean_ci(values, seed=3)
    mean, low, high = first
    assert mean == pytest.approx(133.54) and min(values) <= low < mean < high <= max(values)
    with pytest.raises(ValueError, match="at least one value"):
        records.mean_ci([])


def test_the_committed_page_is_what_the_committed_records_give():
    import summary

    assert summary.PAGE.read_text() == summary.build(records.load_records()), (
        "docs/at_a_glance.md differs from the records: run python benchmarks/summary.py")


def test_a_cell_shows_stale_missing_or_the_interval():
    import summary

    stale = record(depends_on={"library:fit_world_model.lr_schedule": "constant"})
    assert summary.cell(stale, "eval return") == "STALE (library:fit_world_model.lr_schedule was constant, now cosine)"
    assert summary.cell(None, "eval return") == "missing"
    mean, low, high = records.mean_ci([200.0, 180.0])
    assert summary.cell(record(), "eval return") == f"{summary.fmt(mean)} [{summary.fmt(low)}, {summary.fmt(high)}]"
    assert summary.cell(record(values={"0": 3.0}, reduction="200 x 5"), "other") == "3.00 (200 x 5; eval return)"


def defaults_rows():
    """(library keyword, library default, recipe key, recipe default) cells of docs/defaults.md's tables."""
    text = (records.ROOT / "docs" / "defaults.md").read_text()
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("| ") and len(cells) == 6 and not set(cells[1]) <= set("- "):
            yield cells


def test_defaults_page_matches_the_signatures_and_the_recipe_config():
    import ast

    import yaml

    checked = 0
    for _, keyword, default, recipe_key, recipe_default, _ in defaults_rows():
        if keyword.startswith("`") and keyword != "library keyword":
            name, _, kwarg = keyword.strip("`").rpartition(".")
            parameter = records.library_parameter(records._library_callable(name), kwarg)
            assert parameter is not None, f"docs/defaults.md: {keyword} is no keyword of {name}"
            assert ast.literal_eval(default.strip("`")) == parameter.default, (
                f"docs/defaults.md says {keyword} defaults to {default}; the signature says {parameter.default!r}")
            checked += 1
        if recipe_key.startswith("`") and recipe_default.startswith("`"):
            config = "model/pets" if "(`model=pets`)" in recipe_key else "base"
            key = recipe_key.split("`")[1].lstrip("+")
            assert yaml.safe_load(recipe_default.strip("`")) == records.current_default(f"{config}:{key}"), (
                f"docs/defaults.md says {recipe_key} defaults to {recipe_default} in {config}")
    assert checked >= 25


def test_a_record_of_a_new_condition_gets_a_row_beside_its_task():
    import summary

    extra = record(family="robustness", condition="frozen:no_such_variable", metric="PD")
    rows = summary.group(records.load_records() + [extra])
    labels = [label for label, _ in rows]
    at = labels.index("Cartpole, frozen:no_such_variable")
    assert labels[at - 1].startswith("Cartpole, ") and rows[at][1] == [extra]
    assert labels[:6] == ["Cartpole", "Pusher", "InvertedPendulum", "Reacher", "PointMaze", "FetchReach"]
