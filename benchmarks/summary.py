"""Rebuild docs/at_a_glance.md, the results-at-a-glance page, from the records under docs/results/data/.

    python benchmarks/summary.py           # writes docs/at_a_glance.md
    python benchmarks/summary.py --check   # exits 1 when the committed page differs from the records'

One row per question (a task's return, a robustness condition, an intervention, a structure's
recovery, a cost); one cell per model: the mean over training seeds and its 95% bootstrap
interval (``records.mean_ci``), "STALE (...)" when a default the record depends on has changed
since it was measured (``records.is_stale``), "missing" where no record exists.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import records  # noqa: E402

PAGE = records.ROOT / "docs" / "at_a_glance.md"

#: the rows every page build shows, in order: (label, family, task, condition); a record of any
#: other (family, task, condition) gets a row of its own after them
ROWS = [
    ("Cartpole", "task_return", "cartpole", None),
    ("Pusher", "task_return", "pusher", None),
    ("InvertedPendulum", "task_return", "inverted_pendulum", None),
    ("Reacher", "task_return", "reacher", None),
    ("PointMaze", "task_return", "point_maze", None),
    ("FetchReach", "task_return", "fetch_reach", None),
    ("Cartpole, frozen sensor", "robustness", "cartpole", "frozen"),
    ("Cartpole, observation noise", "robustness", "cartpole", "noise:0.05"),
    ("Cartpole, fixed graph", "robustness", "cartpole", "fixed_graph"),
    ("Pusher, frozen sensor", "robustness", "pusher", "frozen"),
    ("Pusher, observation noise", "robustness", "pusher", "noise:0.05"),
    ("Pusher, fixed graph", "robustness", "pusher", "fixed_graph"),
    ("Wheeled robot, gains v 0.5, omega 1.0", "intervention", "diff_drive", "gain:v=0.5,omega=1.0"),
    ("Wheeled robot, gains v 1.0, omega 0.5", "intervention", "diff_drive", "gain:v=1.0,omega=0.5"),
    ("Wheeled robot, gains v 0.5, omega 0.5", "intervention", "diff_drive", "gain:v=0.5,omega=0.5"),
    ("Wheeled robot, gains v 1.5, omega 1.0", "intervention", "diff_drive", "gain:v=1.5,omega=1.0"),
    ("Structure, Cartpole", "causal_recovery", "cartpole", None),
    ("Structure, wheeled robot", "causal_recovery", "diff_drive", None),
    ("Structure, linear4", "causal_recovery", "linear4", None),
    ("Structure, trig8", "causal_recovery", "trig8", None),
    ("Structure, product12", "causal_recovery", "product12", None),
    ("Parameters, Cartpole", "compute", "cartpole", "parameters"),
    ("Parameters, Pusher", "compute", "pusher", "parameters"),
    ("Parameters, wheeled robot", "compute", "diff_drive", "parameters"),
    ("Multiply-adds per prediction, Cartpole", "compute", "cartpole", "macs"),
    ("Multiply-adds per prediction, Pusher", "compute", "pusher", "macs"),
    ("Planning time, Cartpole", "planning_speed", "cartpole", None),
    ("Planning time, Pusher", "planning_speed", "pusher", None),
]
#: the columns of models compared; any other model goes to the reference column
MAIN = ("cady", "full", "pets")
LABELS = {
    "cady": "CADY", "full": "fully wired", "pets": "PETS", "cady_fixed": "its most likely graph",
    "cady_sample": "CADY, sampled masks", "cady_shadow": "CADY, shadow estimator",
    "cady_paper_fit": "the paper's fit", "simulator": "simulator as model", "random": "random actions",
    "zero_action": "zero action", "torchrl_cem": "torchrl's CEMPlanner", "paper": "the paper", "pets_s": "PETS (S)",
    "pets_small": "PETS (S)",
}


def fmt(x: float) -> str:
    a = abs(x)
    if a >= 100 and float(x).is_integer():
        return f"{x:,.0f}"
    if a >= 1000:
        return f"{x:,.0f}"
    if a >= 10:
        return f"{x:.1f}"
    if a >= 1:
        return f"{x:.2f}"
    if a >= 0.01 or a == 0:
        return f"{x:.3f}"
    return f"{x:.2e}"


def value_text(record: dict) -> str:
    values = list(record["values"].values())
    mean, low, high = records.mean_ci(values)
    return fmt(mean) if len(values) == 1 else f"{fmt(mean)} [{fmt(low)}, {fmt(high)}]"


def cell(record: dict | None, metric: str) -> str:
    if record is None:
        return "missing"
    note = records.stale_note(record)
    text = note if note else value_text(record)
    extras = [record["reduction"]] if "reduction" in record else []
    if record["metric"] != metric:
        extras.append(record["metric"])
    return text + (f" ({'; '.join(extras)})" if extras else "")


TASK_LABELS = {"cartpole": "Cartpole", "pusher": "Pusher", "inverted_pendulum": "InvertedPendulum",
               "reacher": "Reacher", "point_maze": "PointMaze", "fetch_reach": "FetchReach",
               "diff_drive": "Wheeled robot"}
FAMILY_LABELS = {"task_return": "", "robustness": "", "intervention": "", "causal_recovery": "Structure",
                 "compute": "Cost", "planning_speed": "Planning time"}


def extra_label(family: str, task: str, condition: str | None) -> str:
    parts = [FAMILY_LABELS.get(family, family), TASK_LABELS.get(task, task), condition or ""]
    return ", ".join(p for p in parts if p)


def group(all_records: list[dict]) -> list[tuple[str, list[dict]]]:
    """The rows of :data:`ROWS` in order, each with its records; a record of another (family,
    task, condition) gets a row after the last row of its family and task (or family)."""
    by_key: dict[tuple, list[dict]] = {}
    for record in all_records:
        by_key.setdefault((record["family"], record["task"], record["condition"]), []).append(record)
    keys = [(family, task, condition) for _, family, task, condition in ROWS]
    rows = [(label, by_key.pop(key, [])) for (label, *_), key in zip(ROWS, keys)]
    for key, found in sorted(by_key.items(), key=lambda kv: tuple(map(str, kv[0]))):
        family, task, _ = key
        same = ([i for i, k in enumerate(keys) if k[:2] == (family, task)]
                or [i for i, k in enumerate(keys) if k[0] == family])
        at = same[-1] + 1 if same else len(keys)
        keys.insert(at, key)
        rows.insert(at, (extra_label(*key), found))
    return rows


def row_line(label: str, found: list[dict]) -> str:
    models = {r["model"]: r for r in found}
    lead = models.get("cady") or (found[0] if found else None)
    direction = " (higher is better)" if lead and lead["higher_is_better"] else " (lower is better)"
    metric = lead["metric"] + direction if lead else ""
    plain = lead["metric"] if lead else ""
    others = [r for r in found if r["model"] not in MAIN]
    reference = "; ".join(f"{LABELS.get(r['model'], r['model'])}: {cell(r, plain)}" for r in others) or "none"
    seeds = ", ".join(f"{LABELS.get(r['model'], r['model'])} {len(r['values'])}" for r in found) or "-"
    versions = ", ".join(dict.fromkeys(r["code_version"] for r in found)) or "-"
    pages = ", ".join(f"[{p[:-3]}]({p})" for p in dict.fromkeys(r["page"].split("#")[0] for r in found)) or "-"
    cells = [cell(models.get(m), plain) for m in MAIN]
    return "| " + " | ".join([label, metric or "-", *cells, reference, seeds, versions, pages]) + " |"


def current(record: dict | None) -> tuple[float, float, float] | None:
    if record is None or records.is_stale(record):
        return None
    return records.mean_ci(list(record["values"].values()))


def verdicts(rows: list[tuple[str, list[dict]]]) -> tuple[list[str], list[str]]:
    """(helps, does not): per row with a current CADY record, each current fully wired or PETS
    record of the same metric is better for CADY (its mean outside CADY's interval, on CADY's
    worse side), worse (outside, on the better side) or level (inside)."""
    helps, not_helps = [], []
    for label, found in rows:
        models = {r["model"]: r for r in found}
        cady = current(models.get("cady"))
        if cady is None or found[0]["family"] in ("compute", "planning_speed"):
            continue
        sign = 1 if models["cady"]["higher_is_better"] else -1
        for rival in ("full", "pets"):
            other = current(models.get(rival))
            if other is None or models[rival]["metric"] != models["cady"]["metric"]:
                continue
            mean, low, high = cady
            text = f"{label}, CADY {fmt(mean)} [{fmt(low)}, {fmt(high)}] against {LABELS[rival]} {fmt(other[0])}"
            if low <= other[0] <= high:
                not_helps.append(text + " (level)")
            elif sign * (mean - other[0]) > 0:
                helps.append(text)
            else:
                not_helps.append(text + " (behind)")
    return helps, not_helps


def cost_line(rows: list[tuple[str, list[dict]]]) -> str:
    parts = []
    for label, found in rows:
        models = {r["model"]: r for r in found}
        if not found or found[0]["family"] not in ("compute", "planning_speed") or current(models.get("cady")) is None:
            continue
        cady = current(models["cady"])[0]
        rivals = [(m, current(r)) for m, r in models.items() if m not in ("cady", "paper") and current(r) is not None]
        against = ", ".join(f"{LABELS.get(m, m)} {fmt(v[0])} ({v[0] / cady:,.1f}x)" for m, v in rivals)
        parts.append(f"{label.lower()}: CADY {fmt(cady)}" + (f" against {against}" if against else ""))
    return "; ".join(parts) if parts else "no current cost record"


def build(all_records: list[dict]) -> str:
    rows = group(all_records)
    helps, not_helps = verdicts(rows)
    newest = max(all_records, key=lambda r: (r["date"], r["code_version"]))
    lines = [
        "# Results at a glance",
        "",
        "Every cell is built from a record under `docs/results/data/` by `python benchmarks/summary.py`",
        "(a test checks that this page is what the records give). A cell is the mean over training",
        "seeds with its 95% bootstrap interval in brackets; **STALE** names the default that has",
        "changed since the cell was measured (the record keeps the number; the linked page explains",
        "it); **missing** means no measurement at today's code exists. PETS plans with a reduced",
        "planner where its cell says so. Defaults: [Defaults and when to change them](defaults.md).",
        "",
        "```",
        "python benchmarks/summary.py           # rebuilds this page from the records",
        "python benchmarks/summary.py --check   # exits 1 when this page differs from them",
        "```",
        "",
        f"Code version: per row, in its column (the newest record: `{newest['code_version'].split(',')[0]}`,",
        f"{newest['date']}). Each record's command and page say how to measure it again.",
        "",
        "| result | metric | CADY (defaults) | fully wired | PETS | reference | seeds | code version | page |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
        *(row_line(label, found) for label, found in rows),
        "",
        "- **Where CADY helps** (at today's defaults, the other model's mean outside CADY's interval, on",
        "  its worse side): " + ("; ".join(helps) or "none measured") + ".",
        "- **Where it does not** (level: the other model's mean inside CADY's interval; behind: outside,",
        "  on its better side): " + ("; ".join(not_helps) or "none measured") + ".",
        "- **What it costs**: " + cost_line(rows) + ".",
        "",
    ]
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if the committed page differs from the records'")
    parser.add_argument("--out", type=Path, default=PAGE,
                        help="the page to write or check (default docs/at_a_glance.md)")
    args = parser.parse_args(argv)
    text = build(records.load_records())
    if args.check:
        current = args.out.read_text() if args.out.exists() else ""
        if current != text:
            print(f"{args.out} differs from what the records give: run python benchmarks/summary.py")
            return 1
        print(f"{args.out} matches the records")
        return 0
    args.out.write_text(text)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
