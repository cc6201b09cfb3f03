"""Adapting within an episode on Cartpole: detection, recovery and structure after a mid-episode change.

    python benchmarks/adaptation.py --seeds 3 [--trials 3] [--out runs/bench_adaptation]
    python benchmarks/adaptation.py --smoke       # CI: 1 seed, tiny models, one short episode per cell
    for k in 0 1 2; do python benchmarks/adaptation.py --only-seed $k ... & done; wait
    python benchmarks/adaptation.py --summarise ...   # the same options: the tables of every seed run

Models come from the recipe (``recipes/cady_mbrl.py``, ``--trials`` planner trials, the run
folders under ``--out`` reused when there): CADY with the cartpole config, PETS with
``model=pets`` at :data:`PETS_PLANNER` (``--pets-preset``: the 5 x 3 x 200 ensemble, or the
paper's PETS (S), ``pets_s``). Per seed, each model's detector is
calibrated on one unchanged planner episode of its own, then every method runs the same episodes
(env seeds and change step shared): :data:`CHANGES` from step ``--change-at`` on, applied by
the library's transforms (:class:`~torchrl_cady.envs.FrozenSensor`,
:class:`~torchrl_cady.envs.ControlGain`), and ``--unchanged`` unchanged episodes for false alarms
and the reference reward. Methods (:data:`METHODS`): ``none`` (CADY, detector only), ``finetune``
(CADY's f^D refitted on the window, its structure kept: the paper's Q3), ``pets_finetune`` (PETS
the same) and ``reestimate`` (``adapt_cady``: f^C, p and f^D on the window), all through
``recipes/adaptation.py``'s :class:`EpisodeAdapter` at its defaults.

Per-step reward for recovery: ``1 - min(1, (theta / theta_max)^2)`` while the pole is up, 0 after
a fall; "recovered" is the first step after the change from which its trailing 10-step mean stays
within 10% of the same model's unchanged episode (same seed) to the end; a fall never recovers.
Prints one table per measure; the last line is one JSON object (``rows``: every episode).
"""
from __future__ import annotations

import copy
import json
import math
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch
from omegaconf import OmegaConf
from torchrl.envs import Compose, TransformedEnv
from torchrl.envs.utils import step_mdp

RECIPES = Path(__file__).resolve().parents[1] / "recipes"
sys.path.insert(0, str(RECIPES))
import adaptation as A  # noqa: E402
import run_folder as RF  # noqa: E402
import utils_cady_mbrl as U  # noqa: E402
import utils_robustness as R  # noqa: E402
from seed_stats import seed_parser  # noqa: E402  (beside this script)
from torchrl_cady.adaptation import ChangeDetector  # noqa: E402
from torchrl_cady.envs import ControlGain, FrozenSensor  # noqa: E402
from torchrl_cady.envs.cartpole import THETA_THRESHOLD_RADIANS  # noqa: E402

#: change name -> transform from step k on (Cartpole: x, x_dot, theta, theta_dot; one action, the force)
CHANGES = {
    "frozen_x_dot": lambda k: FrozenSensor(1, start_step=k),
    "frozen_theta_dot": lambda k: FrozenSensor(3, start_step=k),
    "force_halved": lambda k: ControlGain(0.5, start_step=k),
    "force_reversed": lambda k: ControlGain(-1.0, start_step=k),
}
FROZEN = {"frozen_x_dot": 1, "frozen_theta_dot": 3}  # the frozen input's row of p
#: method -> (model, EpisodeAdapter method)
METHODS = {"none": ("cady", "detect"), "finetune": ("cady", "finetune"), "pets_finetune": ("pets", "finetune"),
           "reestimate": ("cady", "reestimate")}
PETS_PLANNER = ["planner.population=200", "planner.particles=5"]  # docs/learning_curves.md's PETS
SMOKE = ["task.random_steps=40", "task.max_steps=20", "planner.horizon=4", "planner.iterations=2",
         "planner.population=30", "fit.epochs=1", "eval.episodes=0"]
SMOKE_CADY = ["model.ig_samples=100", "model.ig_steps=4"]


def trained(kind: str, seed: int, args, out: Path):
    """``(config, task, f^C or None, f^D)`` of a recipe run (trained now unless already there)."""
    overrides, name = [f"seed={seed}", f"trials={args.trials}", "eval.episodes=0"], f"{kind}_seed{seed}"
    if kind == "pets":
        overrides += ["model=pets", f"model.preset={args.pets_preset}",
                      *(["planner.particles=2"] if args.smoke else PETS_PLANNER)]
        name = f"pets_{args.pets_preset}_seed{seed}"
    overrides += (SMOKE + (SMOKE_CADY if kind == "cady" else [])) if args.smoke else []
    run_dir = R.train_with_recipe("cartpole", overrides, out / name, torch.device("cpu"))
    ckpt = RF.load_checkpoint(run_dir / "checkpoint.pt")
    cfg = OmegaConf.create(ckpt["config"])
    task = U.resolve_task(cfg)
    f_c, f_d = U.make_world_models(cfg, task)
    f_d.load_state_dict(ckpt["f_d"])
    if f_c is not None:
        f_c.load_state_dict(ckpt["f_c"])
    return cfg, task, f_c, f_d.eval()


def upright(theta: torch.Tensor) -> torch.Tensor:
    return 1.0 - (theta / THETA_THRESHOLD_RADIANS).square().clamp_max(1.0)


def plan_episode(model, change: str | None, seed: int, args):
    """``(env, planner, f^C copy, f^D copy)`` for one episode on env seed ``seed`` under ``change``
    (``None``: unchanged), env and torch seeded."""
    cfg, task, f_c, f_d = (model[0], model[1], copy.deepcopy(model[2]), copy.deepcopy(model[3]))
    env = task.make_env(seed=seed)
    planner = U.make_planner(cfg, f_d, task, env.action_spec)
    transform = CHANGES[change](args.change_at) if change else None
    env = TransformedEnv(env, Compose(*[t for t in (transform, planner.make_tensordict_primer()) if t is not None]))
    env.set_seed(seed)
    torch.manual_seed(seed)
    return env, planner, f_c, f_d


def stepped(env, planner, max_steps: int, watch=None):
    """The episode (until done or ``max_steps``), ``watch`` called on each transition as it happens."""
    td, steps = env.reset(), []
    with torch.no_grad():
        for _ in range(max_steps):
            td = env.step(planner(td))
            steps.append(td.clone())
            if watch is not None:
                watch(td.unsqueeze(0))
            if td["next", "done"].any():
                break
            td = step_mdp(td)
    return torch.stack(steps)


def calibration_state(model, seed: int, args, least: int | None = None) -> dict:
    """A detector on ``model``'s f^D calibrated on unchanged planner episodes (env seeds ``seed``,
    ``seed + 1``, ...: as many as give ``least`` transitions, default ``--calibration-steps``, at
    most 10): its state dict."""
    least = args.calibration_steps if least is None else least
    episodes, count = [], 0
    while count < least and len(episodes) < 10:
        env, planner, _, f_d = plan_episode(model, None, seed + len(episodes), args)
        episodes.append(stepped(env, planner, args.max_steps))
        count += episodes[-1].numel()
    detector = ChangeDetector(model[3], **args.detector)
    detector.calibrate(torch.cat(episodes), generator=torch.Generator().manual_seed(seed))
    return detector.state_dict()


def run_episode(model, change: str | None, method: str, seed: int, args, detector_state: dict) -> dict:
    """One episode of ``method`` under ``change`` (``None``: unchanged) on env seed ``seed``."""
    env, planner, f_c, f_d = plan_episode(model, change, seed, args)
    detector = ChangeDetector(f_d, **args.detector)
    detector.load_state_dict(detector_state)
    kind = METHODS[method][1]
    adapter = A.EpisodeAdapter(detector, f_c if kind == "reestimate" else None, f_d, method=kind, window=args.window,
                               fit=dict(lr=args.lr_pets) if METHODS[method][0] == "pets" else {},
                               estimate=U.estimate_kwargs(model[0]) if kind == "reestimate" else None,
                               generator=torch.Generator().manual_seed(seed))
    p_before = f_d.structure.probs.tolist() if hasattr(f_d, "structure") else None
    t0 = time.perf_counter()
    rollout = stepped(env, planner, args.max_steps, adapter)
    steps = rollout.numel()
    reward = torch.zeros(args.max_steps)  # 0 after a fall
    theta = rollout["next", "observation"][:, 2]  # theta is never frozen here: the true angle
    reward[:steps] = upright(theta) * (~rollout["next", "terminated"].reshape(-1)).float()
    return {"steps": steps, "return": rollout["next", "reward"].sum().item(), "reward": reward.tolist(),
            "return_after": rollout["next", "reward"][args.change_at:].sum().item(),
            "alarms": adapter.alarm_steps, "adaptations": adapter.adaptations, "p_before": p_before,
            "wall_s": time.perf_counter() - t0}


def recovery(reward: list[float], reference: list[float], k: int, window: int = 10) -> float:
    """Steps after ``k`` until the trailing ``window``-step mean of ``reward`` stays within 10% of
    ``reference``'s mean over the same steps; ``inf`` when it never does (a fall)."""
    target = 0.9 * statistics.fmean(reference[k:])
    ok = [statistics.fmean(reward[max(k, t - window + 1): t + 1]) >= target for t in range(k, len(reward))]
    for t in range(len(ok)):
        if all(ok[t:]):
            return float(t)
    return math.inf


def spread(values) -> str:
    """``median [min, max]`` (``never``: inf), or ``-``."""
    values = [v for v in values if v is not None]
    if not values:
        return "-"
    f = lambda v: "never" if math.isinf(v) else f"{v:.3g}"  # noqa: E731
    return f"{f(statistics.median(values))} [{f(min(values))}, {f(max(values))}]"


def num(value):
    """JSON-safe: inf as the string ``"never"``."""
    return "never" if isinstance(value, float) and math.isinf(value) else value


def summarise(rows: list[dict], args) -> dict:
    k = args.change_at
    reference = {(r["seed"], r["method"]): r["reward"] for r in rows
                 if r["change"] == "unchanged" and r["episode_seed"] == 20_000 + 100 * r["seed"]}
    # detection, per model: the first alarm at or after the change; false alarms: before it and on unchanged episodes
    detection, false_alarms = {}, {}
    for kind, method in (("cady", "none"), ("pets", "pets_finetune")):
        alarms = steps = 0
        for r in rows:
            if r["change"] == "unchanged" and r["method"] == kind:
                alarms, steps = alarms + len(r["alarms"]), steps + r["steps"]
            elif r["change"] != "unchanged" and METHODS[r["method"]][0] == kind:
                alarms, steps = alarms + sum(a < k for a in r["alarms"]), steps + min(k, r["steps"])
        false_alarms[kind] = {"per_1000": 1000 * alarms / max(steps, 1), "alarms": alarms, "steps": steps}
        for change in CHANGES:
            delays = [next((a - k for a in r["alarms"] if a >= k), math.inf) for r in rows
                      if r["change"] == change and r["method"] == method]
            detection[f"{change}.{kind}"] = delays
    print(f"\nfalse alarms per 1,000 in-distribution steps: " + ", ".join(
        f"{kind} {v['per_1000']:.2f} ({v['alarms']} in {v['steps']})" for kind, v in false_alarms.items()))
    print(f"\ndetection delay, steps after the change at step {k} (median [min, max] over seeds):")
    print(f"{'change':<18}{'CADY':>22}{'PETS':>22}")
    for change in CHANGES:
        print(f"{change:<18}{spread(detection[change + '.cady']):>22}{spread(detection[change + '.pets']):>22}")
    recovery_table, compute, structure = {}, [], {}
    print(f"\nafter the change: return (steps alive of {args.max_steps - k}) | steps to recover (median [min, max]):")
    print(f"{'change':<18}" + "".join(f"  {m:>32}" for m in METHODS))
    for change in CHANGES:
        cells = []
        for method in METHODS:
            mine = [r for r in rows if r["change"] == change and r["method"] == method]
            returns = [r["return_after"] for r in mine]
            rec = [recovery(r["reward"], reference[(r["seed"], METHODS[method][0])], k) for r in mine]
            recovery_table[f"{change}.{method}"] = {"return_after": returns, "recovery_steps": [num(v) for v in rec]}
            cells.append(f"{spread(returns)} | {spread(rec)}")
            for r in mine:
                compute += [{"method": method, **{key: v for key, v in a.items() if key != "probs"}}
                            for a in r["adaptations"]]
                # p after the first adaptation whose window lies wholly after the change
                after = next((a["probs"] for a in r["adaptations"] if a["step"] - args.window >= k), None)
                if method == "reestimate" and change in FROZEN and after is not None:
                    row = FROZEN[change]
                    structure.setdefault(change, []).append({"before": r["p_before"][row], "after": after[row]})
        print(f"{change:<18}" + "".join(f"  {c:>32}" for c in cells))
    print("\ncompute per adaptation (seconds, median [min, max]; the planner waits that long, "
          "= steps of a 50 Hz system):")
    per_method = {}
    for method in ("finetune", "pets_finetune", "reestimate"):
        mine = [c for c in compute if c["method"] == method]
        if not mine:
            continue
        total = [c["seconds"] for c in mine]
        phases = {p: [c["phases"].get(p, 0.0) for c in mine] for p in ("fit_c", "estimate", "fit_d")}
        per_method[method] = {"count": len(mine), "seconds": total, **phases,
                              "steps_at_50hz": [t / 0.02 for t in total]}
        print(f"  {method:<14} {len(mine):>3} adaptations: total {spread(total)}, f^C fit {spread(phases['fit_c'])}, "
              f"estimate {spread(phases['estimate'])}, f^D fit {spread(phases['fit_d'])}")
    print("\np of the edges out of the frozen variable (max over outputs), before -> after re-estimation:")
    for change, values in structure.items():
        print(f"  {change}: " + ", ".join(f"{max(v['before']):.2f} -> {max(v['after']):.2f}" for v in values))
    return {"false_alarms_per_1000": {k: v["per_1000"] for k, v in false_alarms.items()},
            "false_alarms": false_alarms,
            "detection_delay_median": {key: num(statistics.median(v)) if v else None for key, v in detection.items()},
            "detection_delay": {key: [num(d) for d in v] for key, v in detection.items()},
            "recovery": recovery_table, "compute": per_method, "frozen_p": structure}


def plot_episode(rows: list[dict], args, path: Path, change: str = "frozen_x_dot") -> None:
    """Seed 0 under ``change``: reward per step of each method and the unchanged episode, the
    alarms and adaptations, and p before and after re-estimation."""
    plt = U.pyplot()
    fig = plt.figure(figsize=(12, 4.2))
    ax = fig.add_axes([0.05, 0.14, 0.52, 0.76])
    ref = next(r for r in rows if r["seed"] == 0 and r["change"] == "unchanged" and r["method"] == "cady")
    ax.plot(ref["reward"], color="0.6", lw=1.2, label="CADY, unchanged")
    colours = {"none": "tab:red", "finetune": "tab:orange", "pets_finetune": "tab:purple", "reestimate": "tab:blue"}
    reest = None
    for method, colour in colours.items():
        r = next(r for r in rows if r["seed"] == 0 and r["change"] == change and r["method"] == method)
        ax.plot(r["reward"], color=colour, lw=1.2, label=method)
        for a in r["adaptations"][:1]:
            ax.axvline(a["step"], color=colour, ls=":", lw=1)
        if method == "reestimate":
            reest = r
        if method == "none" and r["alarms"]:
            first = next((a for a in r["alarms"] if a >= args.change_at), None)
            if first is not None:
                ax.axvline(first, color="k", ls="--", lw=1, label="first alarm (CADY)")
    ax.axvline(args.change_at, color="k", lw=1.5, label=f"{change} from here")
    ax.set(xlabel="step", ylabel="1 - (theta / theta_max)^2 (0 after a fall)", ylim=(-0.05, 1.05),
           title=f"Cartpole, {change} at step {args.change_at}, seed 0 (dotted: each method's adaptation)")
    ax.legend(fontsize=7, loc="lower left")
    names = ["x", "x_dot", "theta", "theta_dot", "force"]
    for i, (key, title) in enumerate((("p_before", "p before"), ("p_after", "p after re-estimation"))):
        axh = fig.add_axes([0.62 + 0.19 * i, 0.14, 0.16, 0.76])
        probs = (reest or {}).get("p_before") if key == "p_before" else next(
            (a["probs"] for a in (reest or {}).get("adaptations", []) if a["step"] - args.window >= args.change_at), None)
        if probs is not None:
            axh.imshow(probs, vmin=0, vmax=1, cmap="viridis")
            for (a, b), v in __import__("numpy").ndenumerate(__import__("numpy").array(probs)):
                axh.text(b, a, f"{v:.2f}", ha="center", va="center", fontsize=7, color="w" if v < 0.6 else "k")
        axh.set_xticks(range(4), [f"d{n}" for n in names[:4]], fontsize=7, rotation=45)
        axh.set_yticks(range(5), names if i == 0 else [""] * 5, fontsize=7)
        axh.set_title(title, fontsize=9)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> dict:
    parser = seed_parser(__doc__, out="runs/bench_adaptation", trials=3)
    parser.add_argument("--change-at", type=int, default=50)
    parser.add_argument("--max-steps", type=int, default=200)
    parser.add_argument("--window", type=int, default=A.AdaptConfig.window)
    parser.add_argument("--unchanged", type=int, default=5, help="unchanged CADY episodes per seed (PETS: 1)")
    parser.add_argument("--lr-pets", type=float, default=1e-3, help="PETS's fine-tuning rate (its fits: 7.5e-4)")
    parser.add_argument("--figure", default=None, help="the episode figure (default OUT/adaptation_episode.png)")
    parser.add_argument("--calibration-steps", type=int, default=600,
                        help="unchanged transitions each detector is calibrated on (whole episodes)")
    parser.add_argument("--pets-preset", default="cartpole", help="cartpole: 5 x 3 x 200; pets_s: the paper's PETS (S)")
    parser.add_argument("--only-seed", type=int, default=None,
                        help="run this seed alone into OUT/rows_seed<k>.json (seeds in parallel processes)")
    parser.add_argument("--summarise", action="store_true", help="summarise OUT/rows_seed*.json, run nothing")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    if args.smoke:
        args.seeds, args.trials, args.change_at, args.max_steps, args.window, args.unchanged = 1, 1, 8, 20, 6, 1
        args.calibration_steps = 20
    out = Path(args.out or ("runs/bench_adaptation" if not args.smoke else tempfile.mkdtemp()))
    args.detector = {key: getattr(A.AdaptConfig, key) for key in ("false_alarm_rate", "drift", "clip", "block")}
    if args.smoke:
        args.detector["block"] = 5
    started, rows = time.perf_counter(), []
    seeds = [] if args.summarise else [args.only_seed] if args.only_seed is not None else range(args.seeds)
    for seed in seeds:
        models = {kind: trained(kind, seed, args, out) for kind in ("cady", "pets")}
        states = {kind: calibration_state(model, 10_000 + 100 * seed, args) for kind, model in models.items()}
        episode_seeds = [20_000 + 100 * seed + i for i in range(args.unchanged)]
        for i, ep_seed in enumerate(episode_seeds):  # unchanged: CADY every one, PETS the first
            for kind in ("cady", "pets") if i == 0 else ("cady",):
                method = "none" if kind == "cady" else "pets_finetune"
                row = run_episode(models[kind], None, method, ep_seed, args, states[kind])
                rows.append({"seed": seed, "episode_seed": ep_seed, "change": "unchanged", "method": kind, **row})
        for change in CHANGES:
            for method, (kind, _) in METHODS.items():
                row = run_episode(models[kind], change, method, episode_seeds[0], args, states[kind])
                rows.append({"seed": seed, "episode_seed": episode_seeds[0], "change": change, "method": method, **row})
            print(f"seed {seed} {change}: " + ", ".join(f"{r['method']} {r['return_after']:.0f}" for r in rows[-4:]),
                  flush=True)
        (out / f"rows_seed{seed}.json").write_text(json.dumps([r for r in rows if r["seed"] == seed]))
    if args.only_seed is not None:
        return {}
    if args.summarise:
        rows = [r for path in sorted(out.glob("rows_seed*.json")) for r in json.loads(path.read_text())]
        args.seeds = len({r["seed"] for r in rows})
    summary = summarise(rows, args)
    plot_episode(rows, args, Path(args.figure) if args.figure else out / "adaptation_episode.png")
    summary.update({"seconds": time.perf_counter() - started, "settings": {
        "seeds": args.seeds, "trials": args.trials, "change_at": args.change_at, "max_steps": args.max_steps,
        "window": args.window, "detector": args.detector, "lr_pets": args.lr_pets, "pets_planner": PETS_PLANNER,
        "pets_preset": args.pets_preset, "unchanged": args.unchanged,
        "calibration_steps": args.calibration_steps}})
    (out / "adaptation.json").write_text(json.dumps({"summary": summary, "rows": rows}))
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
