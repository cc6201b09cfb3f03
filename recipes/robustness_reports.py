"""The reports of the robustness experiments (``recipes/robustness.py``): from the cells of one
experiment, a CSV, a markdown table and a PNG in ``report_dir``."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import torch
from omegaconf import DictConfig

import utils_cady_mbrl as U
import torchrl_cady.envs as envs


def mean(values) -> float:
    values = [v for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))]
    return sum(values) / len(values) if values else float("nan")


def std(values) -> float:
    values = [v for v in values if v is not None and not math.isnan(v)]
    if len(values) < 2:
        return float("nan")
    m = sum(values) / len(values)
    return math.sqrt(sum((v - m) ** 2 for v in values) / (len(values) - 1))


def write_report(rows: list[dict], columns: Sequence[str], stem: Path, title: str, note: str = "") -> str:
    """``stem.csv`` (every column of ``rows``) and ``stem.md`` (``columns``); returns the markdown."""
    U.write_table(rows, stem, formats=["csv"])

    def fmt(v):
        if isinstance(v, float):
            return "nan" if math.isnan(v) else f"{v:.4g}"
        return str(v)

    lines = [f"**{title}**", "", "| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(fmt(row.get(c, "")) for c in columns) + " |" for row in rows]
    if note:
        lines += ["", note]
    text = "\n".join(lines) + "\n"
    U.atomic_write_text(text, stem.with_suffix(".md"))
    return text


def grouped_bars(ax, groups: Sequence[str], series: dict[str, Sequence[float]], errors: dict | None = None) -> None:
    """Bars of each series side by side for every group."""
    width = 0.8 / max(len(series), 1)
    for k, (name, values) in enumerate(series.items()):
        x = [i + (k - (len(series) - 1) / 2) * width for i in range(len(groups))]
        ax.bar(x, values, width, label=name, yerr=None if errors is None else errors.get(name), capsize=2)
    ax.set_xticks(range(len(groups)))
    ax.set_xticklabels(groups, rotation=30, ha="right", fontsize=8)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y")


# --- (a) + (b): frozen sensor and observation noise --------------------------------------------
def perturbation_report(rows: list[dict], cfg: DictConfig) -> dict:
    models = list(cfg.perturbation.models)
    summary, table, ablation = [], [], []
    for task_name in dict.fromkeys(r["task"] for r in rows):
        task_rows = [r for r in rows if r["task"] == task_name]
        conditions = list(dict.fromkeys(r["condition"] for r in task_rows))
        stats = {}
        for m in models:
            ref = mean(r["return"] for r in task_rows if r["model"] == m and r["condition"] == "nominal")
            for c in conditions + ["frozen_mean"]:  # a condition a model skipped reads nan
                stats[m, c] = dict(task=task_name, model=m, condition=c, n=0, return_mean=float("nan"),
                                   return_std=float("nan"), pd=float("nan"))
            for c in (c for c in conditions if any(r["model"] == m and r["condition"] == c for r in task_rows)):
                returns = [r["return"] for r in task_rows if r["model"] == m and r["condition"] == c]
                x = mean(returns)
                stats[m, c] = dict(task=task_name, model=m, condition=c, n=len(returns), return_mean=x,
                                   return_std=std(returns), pd=(x - ref) / abs(ref))
            frozen = [stats[m, c]["pd"] for c in conditions if c.startswith("frozen_") and stats[m, c]["n"]]
            if frozen:
                stats[m, "frozen_mean"].update(n=len(frozen), pd=mean(frozen))
        label = {r["condition"]: f"frozen {r['variable']}" for r in task_rows if r["variable"]}
        label.update(nominal="nominal", noise=f"noise var {cfg.perturbation.noise_variance}",
                     frozen_mean="frozen, mean PD")
        for c in [*conditions, "frozen_mean"]:
            summary += [stats[m, c] for m in models]
            line = {"task": task_name, "condition": label[c]}
            for m in models:
                s = stats[m, c]
                if not s["n"]:
                    line[m] = "not run"
                elif c == "frozen_mean":
                    line[m] = f"{s['pd']:+.1%}"
                else:  # one episode has no spread to show
                    spread = f" ± {s['return_std']:.1f}" if s["n"] > 1 else ""
                    line[m] = f"{s['return_mean']:.1f}{spread} ({s['pd']:+.1%})"
            table.append(line)
            if "cady" in models and "cady_fixed" in models and c != "frozen_mean" and stats["cady_fixed", c]["n"]:
                dist, fixed = stats["cady", c]["return_mean"], stats["cady_fixed", c]["return_mean"]
                ablation.append(_ablation_line(task_name, label[c], dist, fixed))
        if "cady" in models and "cady_fixed" in models:  # every episode both ran, pooled
            both = [c for c in conditions if stats["cady_fixed", c]["n"]]
            pooled = {m: mean(r["return"] for r in task_rows if r["model"] == m and r["condition"] in both)
                      for m in ("cady", "cady_fixed")}
            ablation.append(_ablation_line(task_name, "all of the above, pooled", pooled["cady"], pooled["cady_fixed"]))
    p = cfg.perturbation
    report = Path(cfg.report_dir)
    stem = "perturbation_" + "_".join(p.tasks)
    note = (f"Mean ± std of the episode return (env reward) over episodes (no std for one episode); in brackets "
            f"PD = (x - x_ref) / |x_ref| "
            f"against the same model's nominal mean. Reps: nominal {p.nominal_reps}, frozen {p.frozen_reps} per "
            f"variable, noise {p.noise_reps}.")
    write_report(table, ["task", "condition", *models], report / stem, "(a) Degradation under perturbations", note)
    write_report(summary, ["task", "model", "condition", "n", "return_mean", "return_std", "pd"],
                 report / f"{stem}_long", "(a) Per model and condition")
    if ablation:
        write_report(ablation, list(ablation[0]), report / stem.replace("perturbation", "fixed_graph"),
                     "(b) Fixed most likely graph vs the distribution",
                     "Relative change of the mean return, same seeds and perturbations.")
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    fig, axes = U.pyplot().subplots(1, len(tasks), figsize=(6 * len(tasks), 3.6), squeeze=False)
    for ax, task_name in zip(axes[0], tasks):
        conds = [s["condition"] for s in summary
                 if s["task"] == task_name and s["model"] == models[0] and s["condition"] != "nominal"]
        series = {m: [100 * stats_pd(summary, task_name, m, c) for c in conds] for m in models}
        labels = {r["condition"]: f"frozen {r['variable']}" for r in rows if r["variable"]}
        grouped_bars(ax, [labels.get(c, c.replace("_", " ")) for c in conds], series)
        ax.set_ylabel("PD of the return [%]")
        ax.set_title(f"{task_name}: degradation vs nominal")
    U.save_figure(fig, report / f"{stem}.png")
    return {"rows": summary, "table": table, "ablation": ablation}


def _ablation_line(task_name: str, condition: str, dist: float, fixed: float) -> dict:
    return {"task": task_name, "condition": condition, "cady (distribution)": f"{dist:.1f}",
            "cady_fixed (most likely graph)": f"{fixed:.1f}",
            "fixed vs distribution": f"{(fixed - dist) / abs(dist):+.1%}"}


def stats_pd(summary: list[dict], task: str, model: str, condition: str) -> float:
    return next(s["pd"] for s in summary if (s["task"], s["model"], s["condition"]) == (task, model, condition))


# --- (c): control-gain interventions on the wheeled robot --------------------------------------
def intervention_report(rows: list[dict], cfg: DictConfig) -> dict:
    c, report = cfg.intervention, Path(cfg.report_dir)
    metrics = ["mse_before", "mse_after_recent", "mse_after", "mse_finetuned"]
    summary = []
    for gains in dict.fromkeys(r["gains"] for r in rows):
        for m in c.models:
            cell = [r for r in rows if r["gains"] == gains and r["model"] == m]
            line = {"gains (v x omega)": gains, "model": m, "seeds": len(cell)}
            line.update({k: mean(r[k] for r in cell) for k in metrics})
            line["finetuned / before"] = line["mse_finetuned"] / line["mse_before"]
            summary.append(line)
    k0, k1, total = c.nominal_steps, c.nominal_steps + c.finetune_steps, c.nominal_steps + c.intervention_steps
    note = (f"One-step MSE (raw units, mean over x, y, theta) of the predictive mean. before: steps [0, {k0}) "
            f"(nominal, unseen in training); after_recent: [{k0}, {k1}) under the gains, before fine-tuning (the "
            f"fine-tuning data); after: [{k1}, {total}) before fine-tuning; finetuned: [{k1}, {total}) after "
            f"fine-tuning on [{k0}, {k1}). Mean over {c.seeds} seeds.")
    write_report(summary, list(summary[0]), report / "intervention", "(c) Control-gain interventions", note)
    schedules = list(dict.fromkeys(r["gains"] for r in rows))
    fig, axes = U.pyplot().subplots(1, len(schedules), figsize=(3.4 * len(schedules), 3.4), squeeze=False,
                                    sharey=True)
    for ax, gains in zip(axes[0], schedules):
        by_model = {s["model"]: s for s in summary if s["gains (v x omega)"] == gains}
        series = {k.removeprefix("mse_"): [by_model[m][k] for m in c.models] for k in metrics}
        grouped_bars(ax, list(c.models), series)
        ax.set_yscale("log")
        ax.set_title(f"gains v x omega = {gains}", fontsize=9)
    axes[0][0].set_ylabel("one-step MSE")
    U.save_figure(fig, report / "intervention.png")
    return {"rows": summary}


# --- (d): navigation under observation noise ---------------------------------------------------
def navigation_report(rows: list[dict], cfg: DictConfig) -> dict:
    n, report = cfg.navigation, Path(cfg.report_dir)
    summary = []
    for variance in n.noise_variances:
        for m in n.models:
            cell = [r for r in rows if r["variance"] == variance and r["model"] == m]
            summary.append({"noise variance": variance, "model": m, "episodes": len(cell),
                            "success rate": mean(float(r["success"]) for r in cell),
                            "time [s] (successes)": mean(r["time_s"] for r in cell),
                            "distance [m]": mean(r["distance_m"] for r in cell),
                            "waypoints reached": mean(r["waypoints_reached"] for r in cell)})
    mission = envs.diff_drive.MISSIONS[n.mission]
    note = (f"MPPI ({n.planner.propagation} propagation) on {n.mission} ({len(mission.waypoints)} waypoints, limit "
            f"{n.max_steps or mission.max_steps} steps of "
            f"{envs.diff_drive.DIFF_DRIVE_DT} s), Gaussian observation noise of the given variance on x, y, theta; "
            f"{n.reps} episodes per cell. Time is averaged over successful episodes only.")
    write_report(summary, list(summary[0]), report / "navigation", "(d) Navigation under observation noise", note)
    plt = U.pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.4))
    x = [max(v, 1e-3) for v in n.noise_variances]  # variance 0 drawn at 1e-3 on the log axis
    for m in n.models:
        lines = [s for s in summary if s["model"] == m]
        for ax, key in zip(axes, ["success rate", "time [s] (successes)", "distance [m]"]):
            ax.plot(x, [s[key] for s in lines], marker="o", label=m)
            ax.set_xscale("log")
            ax.set_xlabel("observation noise variance (0 at 1e-3)")
            ax.set_ylabel(key)
            ax.grid(alpha=0.3)
    axes[0].legend()
    U.save_figure(fig, report / "navigation.png")
    # the true paths of the first episode of every cell
    fig, axes = plt.subplots(len(n.models), len(n.noise_variances),
                             figsize=(2.2 * len(n.noise_variances), 2.3 * len(n.models)), squeeze=False)
    waypoints = torch.tensor(mission.waypoints)
    for i, m in enumerate(n.models):
        for j, variance in enumerate(n.noise_variances):
            ax = axes[i][j]
            ax.plot(waypoints[:, 0], waypoints[:, 1], "o", color="tab:orange", ms=4)
            for r in (r for r in rows if r["model"] == m and r["variance"] == variance):
                path = torch.tensor(r["path"])
                ax.plot(path[:, 0], path[:, 1], lw=0.8, color="tab:green" if r["success"] else "tab:red")
            ax.set_title(f"{m}, var {variance}", fontsize=8)
            ax.set_aspect("equal", adjustable="datalim")
    U.save_figure(fig, report / "navigation_paths.png", dpi=110)
    return {"rows": summary}
