"""What Pusher recipe runs did, read from their run folders: the training episodes' reward terms,
the last f^D's open-loop errors and object motion, a refit with one more episode, and episodes
handed between the learned model and the simulator.

    python benchmarks/pusher_runs.py RUN ... [--window 11 15] [--horizon 25]
    python benchmarks/pusher_runs.py RUN ... --refit-with TRAIN TEST [--plan-seeds SEED ...]
    python benchmarks/pusher_runs.py RUN ... --plan-seeds SEED ... --handover T ...

``RUN``: Pusher recipe run folders (``recipes/cady_mbrl.py --config-name pusher``); they are only
read. The last line is one JSON object: ``runs``, the reward terms and object-goal distances of
each run's training episodes of ``--window`` (trials 11-15 by default), read from its
checkpoint's replay buffer; ``open_loop``: :func:`open_loop`'s errors of its last f^D on its last
episode; ``object_motion``: :func:`run_object_motion`, the direction and length of the object's
one-step motion under that f^D, where the object moves, on the transitions it was fitted on and
on its last episode; with ``--refit-with TRAIN TEST`` (two episodes saved by
``benchmarks/pusher_ceiling.py --save``), ``refit``: :func:`refit_with`, whether the run's f^D
learns pushes from one more episode, and with ``--plan-seeds SEED ...`` too, the episodes each
refitted f^D plans from those seeds; with ``--handover T ...`` and ``--plan-seeds``,
``handover``: :func:`handover`, episodes from those seeds that each run's f^D plans alone, or for
the first ``T`` actions with the simulator after, or the other way round, the chosen plans judged
by both models every 10 steps (where in an episode, reaching or pushing, the learned model
loses, and whether it promises more than it gets).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from pusher_ceiling import OBJECT, TIP, SimulatorModel, episode, object_goal, object_goal_distance, terms
from torchrl_cady import fit_cady
from torchrl_cady.checks import check_number
from torchrl_cady.envs.pusher import pusher_reward
from torchrl_cady.planners import PlannerTimings

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))
import config_schema  # noqa: E402  (a run's config, with the keys added since it was written)
from checkpoint_file import load_checkpoint  # noqa: E402  (the recipes' checkpoint format)
from utils_cady_mbrl import estimate_kwargs, fit_kwargs, make_planner, make_world_models, resolve_task  # noqa: E402  (the recipe's)
from utils_robustness import load_trained  # noqa: E402  (a finished run's config, task and f^D)

__all__ = ["Handover", "handover", "main", "object_motion", "open_loop", "open_loop_errors", "refit_with", "run_object_motion",
           "run_terms"]


class Handover:
    """A policy that plans with ``first`` for an episode's first ``at`` actions and with ``second``
    after, ``first``'s warm-start plan passed on (both planners must share horizon and action
    bounds): which phase of an episode does a model lose? ``timings`` holds every call's;
    ``after(step, planner, tensordict)``, if given, is called after each step's plan."""

    def __init__(self, first, second, at: int, after=None) -> None:
        self.first, self.second, self.at, self.after = first, second, at, after
        self.steps, self.timings = 0, PlannerTimings()

    def make_tensordict_primer(self):
        return self.first.make_tensordict_primer()

    def __call__(self, tensordict):
        step, self.steps = self.steps, self.steps + 1
        planner = self.first if step < self.at else self.second
        started = time.perf_counter()
        out = planner(tensordict)
        self.timings.add(1000.0 * (time.perf_counter() - started))
        if self.after is not None:
            self.after(step, planner, out)
        return out


def run_terms(run_dir: Path, window: tuple[int, int]) -> dict:
    """The same figures for the training episodes ``window`` (trials, both ends included) of a
    Pusher recipe run, read from its checkpoint's replay buffer and config (trial 0 holds the
    random steps, each later trial one episode)."""
    ckpt = load_checkpoint(run_dir / "checkpoint.pt")
    task = ckpt["config"]["task"]
    if task["name"] != "pusher":
        raise ValueError(f"{run_dir} is a {task['name']!r} run, not a Pusher one")
    data, first_steps, steps = ckpt["buffer"]["data"], task["random_steps"], task["max_steps"]
    obs, action, after = data["observation"], data["action"], data["next"]["observation"]
    rows = []
    for trial in range(window[0], window[1] + 1):
        part = slice(first_steps + (trial - 1) * steps, first_steps + trial * steps)
        if trial < 1 or after[part].shape[0] != steps:
            raise ValueError(f"{run_dir}: planner trial {trial} is not in its replay buffer "
                             f"({after.shape[0]} steps: trials 1-{(after.shape[0] - first_steps) // steps})")
        first, last = obs[part][0], after[part][-1]
        rows.append({"trial": trial, "return": pusher_reward(obs[part], action[part], after[part]).sum().item(),
                     **terms(after[part], action[part]),
                     "object_goal_start": object_goal(first), "object_goal_end": object_goal(last)})
    return {key: [r[key] for r in rows] for key in rows[0]}


def last_model(run_dir: Path):
    """A Pusher run's last f^D (the checkpoint's: fitted before the last trial, which it then
    planned, so that episode is not in its fit), its replay buffer's ``(obs, action, after)`` and
    its episode length."""
    ckpt = load_checkpoint(run_dir / "checkpoint.pt")
    cfg = config_schema.recipe_config(ckpt["config"])
    _, f_d = make_world_models(cfg, resolve_task(cfg))
    f_d.load_state_dict(ckpt["f_d"])
    data = ckpt["buffer"]["data"]
    return f_d, (data["observation"], data["action"], data["next"]["observation"]), cfg.task.max_steps


def open_loop(run_dir: Path, *, horizon: int = 25, every: int = 3, moved: float = 0.01) -> dict:
    """How well a Pusher run's last f^D predicts its last episode, open loop, as the planner uses it:
    :func:`open_loop_errors` of :func:`last_model` on that episode, which it was not fitted on."""
    f_d, transitions, steps = last_model(run_dir)
    obs, action, after = (x[-steps:] for x in transitions)
    return open_loop_errors(f_d, obs, action, after, horizon=horizon, every=every, moved=moved)


def object_motion(model, obs: torch.Tensor, action: torch.Tensor, after: torch.Tensor, *,
                  moved: float = 1e-3) -> dict | None:
    """How ``model`` predicts one step of the object's motion in the plane, over the transitions in
    which the object moves more than ``moved`` metres (``obs``, ``action``, ``after``: ``[T, 23]``,
    ``[T, 7]``, ``[T, 23]``): ``count``, and the medians of ``cosine`` (between the predicted
    displacement, from the predictive mean with side-by-side members averaged, and the actual
    one) and of ``length`` (their lengths' ratio, predicted over actual); ``None`` if it never moves."""
    plane = slice(OBJECT.start, OBJECT.start + 2)
    actual = after[:, plane] - obs[:, plane]
    moving = actual.norm(dim=-1) > moved
    if not moving.any():
        return None
    obs, action, actual = obs[moving], action[moving], actual[moving]
    members = getattr(getattr(model, "world_model", model), "members", 1)  # a PartialStateModel's inner model's
    with torch.inference_mode():  # each transition once per member (under "tsinf" row i is member i % members)
        states = model.rollout(obs.repeat_interleave(members, 0), action.repeat_interleave(members, 0)[None],
                               propagation="mean")[1]
    predicted = states.reshape(obs.shape[0], members, -1).mean(1)[:, plane] - obs[:, plane]
    return {"count": int(moving.sum()),
            "cosine": torch.nn.functional.cosine_similarity(predicted, actual, dim=-1).median().item(),
            "length": (predicted.norm(dim=-1) / actual.norm(dim=-1)).median().item()}


def run_object_motion(run_dir: Path, *, moved: float = 1e-3) -> dict:
    """:func:`object_motion` of a Pusher run's last f^D (:func:`last_model`) on the transitions it
    was fitted on (``"fitted"``: every episode but the last) and on its last episode (``"last
    episode"``, which it planned and was not fitted on)."""
    f_d, (obs, action, after), steps = last_model(run_dir)
    return {name: object_motion(f_d, obs[part], action[part], after[part], moved=moved)
            for name, part in (("fitted", slice(0, -steps)), ("last episode", slice(-steps, None)))}


def open_loop_errors(model, obs: torch.Tensor, action: torch.Tensor, after: torch.Tensor, *, horizon: int = 25,
                     every: int = 3, moved: float = 0.01) -> dict:
    """``model`` rolls one episode's recorded actions out on its predictive mean for ``horizon``
    steps from every ``every``-th step (``obs``, ``action``, ``after``: ``[T, 23]``, ``[T, 7]``,
    ``[T, 23]``). Returned: the mean distance between predicted and actual fingertip (``tip``) and
    object (``object``) positions after ``after_steps`` steps (1, 5, 10 and ``horizon``, those
    within it); ``windows``, the number of rollouts; and over the rollouts in which the object
    moved more than ``moved`` metres, ``moving``, their number, ``object_moving``, the model's
    object error there, and ``object_still``, the error of predicting that the object stays where
    it is.
    """
    starts = range(0, obs.shape[0] - horizon + 1, every)
    with torch.inference_mode():
        predicted = torch.stack([model.rollout(obs[t][None], action[t:t + horizon, None], propagation="mean")[1:, 0]
                                 for t in starts])  # [windows, horizon, 23]
    actual = torch.stack([after[t:t + horizon] for t in starts])
    still = torch.stack([obs[t, OBJECT].expand(horizon, 3) for t in starts])
    error = {"tip": (predicted[..., TIP] - actual[..., TIP]).norm(dim=-1),
             "object": (predicted[..., OBJECT] - actual[..., OBJECT]).norm(dim=-1)}
    error_still = (still - actual[..., OBJECT]).norm(dim=-1)
    after_steps = sorted({k for k in (1, 5, 10) if k < horizon} | {horizon})
    at = [k - 1 for k in after_steps]
    out = {"after_steps": after_steps, **{name: e.mean(0)[at].tolist() for name, e in error.items()}}
    moving = error_still[:, -1] > moved
    out.update(windows=len(starts), moving=int(moving.sum()),
               object_moving=error["object"][moving].mean(0)[at].tolist() if moving.any() else None,
               object_still=error_still[moving].mean(0)[at].tolist() if moving.any() else None)
    return out


def refit_with(run_dir: Path, train: Path, test: Path, *, horizon: int = 25, plan_seeds=(),
               steps: int | None = None) -> dict:
    """Does a run's f^D learn pushes when its data hold some? From the run's final f^C and f^D,
    :func:`~torchrl_cady.fit_cady` with the run's fit and estimate settings refits both on (a) the
    run's replay buffer and (b) the buffer plus the saved episode ``train`` (``--save``'s format);
    :func:`open_loop_errors` of each refitted f^D on the saved episode ``test``, which neither fit
    saw. Returns ``{"buffer": errors, "buffer + train": errors}``; with ``plan_seeds``, each
    errors dict also holds ``"planned"``: :func:`episode` rows of the recipe's planner (the run's
    settings) on that refitted f^D, one episode of ``steps`` (the run's episode length) from each
    env seed."""
    ckpt = load_checkpoint(run_dir / "checkpoint.pt")
    cfg = config_schema.recipe_config(ckpt["config"])
    if cfg.model.name != "cady":
        raise ValueError(f"{run_dir} is a {cfg.model.name!r} run; refit_with refits CADY runs")

    def transitions(data):  # what a fit reads, of a buffer's or a saved episode's transitions
        return TensorDict(data, batch_size=[data["action"].shape[0]]).select("observation", "action",
                                                                            ("next", "observation"))

    buffer = transitions(ckpt["buffer"]["data"])
    extra, held_out = (torch.load(path, weights_only=True) for path in (train, test))
    fit, dynamics_fit = fit_kwargs(cfg)  # the recipe's own settings
    task = resolve_task(cfg)
    out = {}
    for name, data in (("buffer", buffer), ("buffer + train", torch.cat([buffer, transitions(extra)]))):
        f_c, f_d = make_world_models(cfg, task)
        f_c.load_state_dict(ckpt["f_c"])
        f_d.load_state_dict(ckpt["f_d"])
        fit_cady(f_c, f_d, data, fit=fit, dynamics_fit=dynamics_fit, estimate=estimate_kwargs(cfg),
                 generator=torch.Generator().manual_seed(0))
        out[name] = open_loop_errors(f_d, held_out["observation"], held_out["action"], held_out["next"]["observation"],
                                     horizon=horizon)
        if plan_seeds:
            def learned(env, f_d=f_d):
                return make_planner(cfg, f_d, task, env.action_spec), lambda: None

            out[name]["planned"] = []
            for seed in plan_seeds:
                torch.manual_seed(seed)
                out[name]["planned"].append(episode(learned, seed, steps or cfg.task.max_steps))
    return out


def handover(run_dir: Path, seeds, at, *, steps: int | None = None, threads: int = 1,
             values_every: int | None = 10, samples: int = 16) -> list[dict]:
    """Where in an episode does a run's final f^D lose against the simulator? From each env seed:
    one episode planned by f^D alone (``order`` "learned"), then for each ``T`` in ``at`` one with
    f^D planning the first ``T`` actions and the simulator the rest ("learned -> simulator") and
    one the other way round ("simulator -> learned"), every planner the recipe's
    (:func:`make_planner` with the run's settings) and the plan handed over warm
    (:class:`Handover`), each episode ``steps`` long (the run's episode length by default).

    Rows: :func:`episode`'s, plus ``seed``, ``order``, ``at`` and ``values``: every
    ``values_every`` steps (never with ``None``), the plan just chosen (its last step the middle
    of the action box, as the warm start leaves it) judged by both models: its return over the
    horizon by f^D (``model``, the mean of ``samples`` sampled scores) and by the simulator
    (``simulator``), and the object-goal distance now (``object_goal_now``) and at its end by each
    (``object_goal_end_model``, f^D's mean over ``samples`` rollouts; ``object_goal_end_simulator``).
    The judging restores
    torch's random state after its draws, so the episodes are those planned without it."""
    cfg, task, f_d = load_trained(run_dir, torch.device("cpu"))
    length, rows = steps or cfg.task.max_steps, []
    for seed in seeds:
        handed = [(order, T) for T in at for order in ("learned -> simulator", "simulator -> learned")]
        for order, T in [("learned", None), *handed]:
            values = []

            def planner_for(env, order=order, T=T, values=values):
                model = SimulatorModel(env.base_env._env.unwrapped, threads=threads)
                learned = make_planner(cfg, f_d, task, env.action_spec)
                sim = make_planner(cfg, model, task, env.action_spec)

                def judge(step, planner, td):
                    if values_every is None or step % values_every:
                        return
                    obs, action = td["observation"], td["action"]
                    rest = planner.action_mid + planner.action_scale * td["next", planner.plan_key][:-1]
                    plan = torch.cat([action[None].to(rest.dtype), rest])  # [H, p]
                    state = torch.get_rng_state()
                    with torch.inference_mode():
                        value = torch.stack([learned.score(obs, plan[None]) for _ in range(samples)]).mean()
                        start = obs.to(torch.float32).expand(samples, -1)
                        imagined = learned.predictor.rollout(start, plan[:, None].expand(-1, samples, -1).float())
                        real = model.rollout(start[:1], plan[:, None].float())
                    torch.set_rng_state(state)
                    values.append({"step": step, "planner": "learned" if planner is learned else "simulator",
                                   "model": value.item(), "simulator": sim.score(obs, plan[None]).item(),
                                   "object_goal_now": object_goal(obs),
                                   "object_goal_end_model": object_goal_distance(imagined[-1]).mean().item(),
                                   "object_goal_end_simulator": object_goal_distance(real[-1]).item()})

                first, second = (sim, learned) if order == "simulator -> learned" else (learned, sim)
                return Handover(first, second, length if T is None else T, judge), model.close

            torch.manual_seed(seed)
            row = episode(planner_for, seed, length)
            rows.append({"seed": seed, "order": order, "at": T, **row, "values": values})
    return rows


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", type=Path, help="Pusher recipe run folders (their checkpoints are read)")
    parser.add_argument("--window", nargs=2, type=int, default=(11, 15), help="their trials, both ends included")
    parser.add_argument("--horizon", type=int, default=25, help="open-loop rollout length (the recipe's horizon)")
    parser.add_argument("--threads", type=int, default=2, help="MuJoCo rollout threads (--handover)")
    parser.add_argument("--refit-with", nargs=2, type=Path, default=None, metavar=("TRAIN", "TEST"),
                        help="saved episodes: refit each run with TRAIN added, score both fits on TEST")
    parser.add_argument("--plan-seeds", nargs="+", type=int, default=[], metavar="SEED",
                        help="with --refit-with: each refitted f^D plans one episode from each of these env seeds; "
                             "with --handover: the episodes' env seeds")
    parser.add_argument("--handover", nargs="+", type=int, default=[], metavar="T",
                        help="with --plan-seeds: each run's f^D plans alone, then the first T actions "
                             "with the simulator after, and the other way round")
    args = parser.parse_args(argv)
    for name in ("horizon", "threads"):
        check_number(f"--{name}", getattr(args, name), low=1, integer=True)
    if args.plan_seeds and args.refit_with is None and not args.handover:
        raise ValueError("--plan-seeds plans with the refitted models of --refit-with or in --handover episodes: "
                         "give --refit-with TRAIN TEST or --handover T ... too")
    if args.handover and not args.plan_seeds:
        raise ValueError("--handover hands episodes between the runs' f^D and the simulator, from the env seeds "
                         "of --plan-seeds: give --plan-seeds SEED ... too")
    for seed in args.plan_seeds:
        check_number("--plan-seeds", seed, low=0, integer=True)
    for at in args.handover:
        check_number("--handover", at, low=0, integer=True)
    return args


def main(argv=None) -> dict:
    args = parse_args(argv)
    torch.manual_seed(0)
    started = time.perf_counter()
    result = {}
    result["runs"] = {str(run): run_terms(run, tuple(args.window)) for run in args.runs}
    result["open_loop"] = {str(run): open_loop(run, horizon=args.horizon) for run in args.runs}
    result["object_motion"] = {str(run): run_object_motion(run) for run in args.runs}
    print(f"\ntraining episodes of the runs, trials {args.window[0]}-{args.window[1]} (means):")
    print(f"{'run':<40} {'return':>8} {'near':>8} {'dist':>8} {'control':>8} {'obj-goal start':>15} {'end':>6}")
    for run, row in result["runs"].items():
        mean = {key: float(np.mean(values)) for key, values in row.items()}
        print(f"{run:<40} {mean['return']:>8.2f} {mean['near']:>8.2f} {mean['dist']:>8.2f} "
              f"{mean['control']:>8.2f} {mean['object_goal_start']:>15.3f} {mean['object_goal_end']:>6.3f}")
    print("\nthe object's one-step motion under each run's last f^D, where it moves (> 1 mm): "
          "median cosine with the actual motion, median length ratio (transitions)")
    for run, parts in result["object_motion"].items():
        cell = lambda m: "-" if m is None else f"{m['cosine']:.2f}, {m['length']:.2f} ({m['count']})"  # noqa: E731
        print(f"{run:<40} fitted {cell(parts['fitted']):>20}   last episode {cell(parts['last episode']):>20}")
    steps = " / ".join(map(str, next(iter(result["open_loop"].values()))["after_steps"]))
    shown = dict(result["open_loop"])
    if args.refit_with is not None:
        train, test = args.refit_with
        result["refit"] = {str(run): refit_with(run, train, test, horizon=args.horizon, plan_seeds=args.plan_seeds)
                           for run in args.runs}
        for run, fits in result["refit"].items():
            shown[f"{run} refitted on its buffer, on {test.name}"] = fits["buffer"]
            shown[f"{run} refitted with {train.name}, on {test.name}"] = fits["buffer + train"]
    print(f"\nopen loop (f^D's mean) on each run's last episode unless said; error in metres after {steps} steps:")
    print(f"{'':<4}{'fingertip':>30} {'object (object moving)':>30} {'object stays put':>30}")
    for run, row in shown.items():
        line = lambda v: "-" if v is None else " / ".join(f"{x:.3f}" for x in v)  # noqa: E731
        print(f"{run}  ({row['moving']} of {row['windows']} windows with the object moving)")
        print(f"{'':<4}{line(row['tip']):>30} {line(row['object_moving']):>30} {line(row['object_still']):>30}")
    if args.plan_seeds and args.refit_with is not None:
        print(f"\nepisodes planned by each refitted f^D (the recipe's planner), env seeds {args.plan_seeds}:")
        for run, fits in result["refit"].items():
            for fit, row in fits.items():
                planned = row["planned"]
                print(f"{run} refitted on {'its buffer' if fit == 'buffer' else 'it + ' + train.name}: returns "
                      + ", ".join(f"{r['return']:.2f}" for r in planned)
                      + f" (mean {np.mean([r['return'] for r in planned]):.2f}); object-goal "
                      + ", ".join(f"{r['object_goal_start']:.3f} -> {r['object_goal_end']:.3f}" for r in planned))
    if args.handover:
        result["handover"] = {str(run): handover(run, args.plan_seeds, args.handover, threads=args.threads)
                              for run in args.runs}
        print("\nepisodes handed between each run's f^D and the simulator at step T (tip-object distance "
              "after steps 10, 20, ..., m):")
        print(f"{'run':<40} {'seed':>8} {'order':>22} {'T':>4} {'return':>8} {'near':>8} {'dist':>8} "
              f"{'obj-goal end':>13}  tip-object")
        for run, rows in result["handover"].items():
            for row in rows:
                tips = " ".join(f"{d:.2f}" for d in row["tip_object"][9::10])
                print(f"{run:<40} {row['seed']:>8} {row['order']:>22} {'-' if row['at'] is None else row['at']:>4} "
                      f"{row['return']:>8.2f} {row['near']:>8.2f} {row['dist']:>8.2f} "
                      f"{row['object_goal_end']:>13.3f}  {tips}", flush=True)
        print("\nthe plans judged every 10 steps, per planner: mean of f^D's return minus the simulator's "
              "(> 0: f^D promises more than the plan gives), and of the object's motion over the plan (its "
              "goal distance at the end minus now, m; < 0: toward the goal), f^D's and the simulator's:")
        for run, rows in result["handover"].items():
            for row in rows:
                parts = []
                for who in ("learned", "simulator"):
                    mine = [v for v in row["values"] if v["planner"] == who]
                    if mine:
                        gap = np.mean([v["model"] - v["simulator"] for v in mine])
                        moved = [np.mean([v[f"object_goal_end_{k}"] - v["object_goal_now"] for v in mine])
                                 for k in ("model", "simulator")]
                        parts.append(f"{who}'s plans ({len(mine)}): {gap:+.2f}, object {moved[0]:+.3f} / "
                                     f"{moved[1]:+.3f}")
                at = "" if row["at"] is None else f" at {row['at']}"
                print(f"{run} {row['seed']} {row['order']}{at}: " + "; ".join(parts))
    result["seconds"] = time.perf_counter() - started
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
