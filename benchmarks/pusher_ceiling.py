"""The planner with a perfect model: CEM on Pusher-v5's own MuJoCo simulator.

    python benchmarks/pusher_ceiling.py [--episodes 5] [--seed 1000000] [--horizon 25]
                                        [--population 500] [--iterations 5] [--threads 2] [--smoke]
    python benchmarks/pusher_ceiling.py --episodes 0 --runs RUN ... --plan-seeds SEED ... --handover T ...

What return does the recipe's planner reach on Pusher when the model is not the limit? The world
model here is the simulator itself (:class:`SimulatorModel`): every candidate sequence is rolled
out by MuJoCo (``mujoco.rollout``, ``--threads`` threads) from the live env's full physics
state, object velocity included (the observation lacks it), and scored with the planner's own
objective (:func:`~torchrl_cady.envs.pusher.pusher_reward`). Everything else is the recipe's Pusher
planner: :class:`~torchrl_cady.planners.CEMPlanner` with ``recipes/config/pusher.yaml``'s
settings (horizon 25, population 500, 5 iterations, elite ratio 0.1, alpha 0.1, 1 particle,
warm start), run as a TorchRL policy by ``env.rollout`` on the task's env. The episodes start
from the recipe's evaluation seeds (``eval.seed``, 1000000, 1000001, ...), so the figures sit
beside a run's ``eval/return``.

Reported per episode: the return, its three terms (``-0.5 sum ||obj - tip||``, ``-sum ||obj -
goal||``, ``-0.1 sum ||a||^2``), the object-goal distance at the start and the end, and beside
it the return of zero torques from the same start. The last line is one JSON object:
``returns``, ``mean_return``, ``zero_action_returns``, ``terms`` (``near``, ``dist``,
``control``: one list each), ``object_goal_start``, ``object_goal_end``, ``ms_per_action``,
``settings`` and ``seconds``; with ``--runs DIR ...`` (Pusher recipe run folders), ``runs``: the
same terms and distances for each run's training episodes of ``--window`` (trials 11-15 by
default), read from its checkpoint's replay buffer, and ``open_loop``: :func:`open_loop`'s
errors of its last f^D on its last episode, and ``object_motion``: :func:`run_object_motion`, the
direction and length of the object's one-step motion under that f^D, where the object moves, on
the transitions it was fitted on and on its last episode; with ``--refit-with TRAIN TEST`` (two
``--save`` files), ``refit``: :func:`refit_with`, whether the run's f^D learns pushes from one more episode,
and with ``--plan-seeds SEED ...`` too, the episodes each refitted f^D plans from those seeds;
with ``--handover T ...`` and ``--plan-seeds``, ``handover``: :func:`handover`, episodes from those
seeds that each run's f^D plans alone, or for the first ``T`` actions with the simulator after,
or the other way round, the chosen plans judged by both models every 10 steps (where in an
episode, reaching or pushing, the learned model loses, and whether it promises more than it gets).
About 2.5 s per action on 2 threads here: 4-5 minutes an episode.

``--save DIR`` writes each planned episode's transitions to ``DIR/episode_<seed>.pt`` (plain
tensors, ``torch.load(path, weights_only=True)``), data rich in pushes to fit a model on.

``--smoke`` (CI): one 5-step episode at horizon 3, population 16, 1 iteration, 1 thread.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import mujoco
import mujoco.rollout
import numpy as np
import torch
from torch import nn

from omegaconf import OmegaConf

from tensordict import TensorDict

from torchrl_cady import fit_cady
from torchrl_cady.checks import check_number
from torchrl_cady.envs import PUSHER_TASK
from torchrl_cady.envs.pusher import pusher_reward
from torchrl_cady.planners import CEMPlanner, PlannerTimings

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))
from checkpoint_file import load_checkpoint  # noqa: E402  (the recipes' checkpoint format)
from utils_cady_mbrl import estimate_kwargs, fit_kwargs, make_planner, make_world_models, resolve_task  # noqa: E402  (the recipe's)
from utils_robustness import load_trained  # noqa: E402  (a finished run's config, task and f^D)

__all__ = ["RECIPE_PLANNER", "Handover", "SimulatorModel", "handover", "main", "open_loop", "open_loop_errors",
           "refit_with", "run_terms"]

_STATE = mujoco.mjtState.mjSTATE_FULLPHYSICS
TIP, OBJECT, GOAL = slice(14, 17), slice(17, 20), slice(20, 23)  # in the observation (torchrl_cady.envs.pusher)
#: recipes/config/pusher.yaml's planner (tests/test_recipes.py checks that they agree)
RECIPE_PLANNER = {"horizon": 25, "population": 500, "iterations": 5, "elite_ratio": 0.1, "alpha": 0.1, "particles": 1}


class SimulatorModel(nn.Module):
    """Pusher-v5's simulator as a world model for the planners: ``rollout`` steps MuJoCo.

    ``rollout(start, actions)`` rolls every sequence ``actions`` ``[H, R, 7]`` out from the
    *current* full physics state of ``env`` (a gymnasium ``PusherEnv``; it must be in the state
    ``start`` ``[R, 23]`` shows, which is checked), each action held for the env's ``frame_skip``
    physics steps as ``env.step`` does, and returns the observations ``[H + 1, R, 23]`` that
    ``env.step`` would report: joint angles and velocities from the state, fingertip and object
    positions from two ``framepos`` sensors (of the bodies' frames, what the env's
    ``get_body_com`` reads) added to a copy of the env's model, the goal passed through.
    ``propagation`` is accepted and ignored: the simulator is deterministic. ``predict`` is one
    such step (loc = the next observation, scale zero), the interface the planners check for.
    """

    def __init__(self, env, *, threads: int = 1) -> None:
        super().__init__()
        self.env = env
        spec = mujoco.MjSpec.from_file(env.fullpath)
        for body in ("tips_arm", "object"):
            spec.add_sensor(type=mujoco.mjtSensor.mjSENS_FRAMEPOS, objtype=mujoco.mjtObj.mjOBJ_XBODY, objname=body)
        self.model = spec.compile()
        if (self.model.nq, self.model.nv, self.model.nu) != (env.model.nq, env.model.nv, env.model.nu):
            raise ValueError("the recompiled Pusher model differs from the env's")
        self.threads = threads
        self.datas = [mujoco.MjData(self.model) for _ in range(threads)]
        self.runner = mujoco.rollout.Rollout(nthread=threads)
        self.state_dim, self.action_dim = 23, env.model.nu
        self._state = np.empty(mujoco.mj_stateSize(env.model, _STATE))

    def close(self) -> None:
        self.runner.close()

    def predict(self, obs: torch.Tensor, action: torch.Tensor, mask=None):
        next_obs = self.rollout(obs, action[None])[1]
        return next_obs, next_obs, torch.zeros_like(next_obs)

    def rollout(self, start: torch.Tensor, actions: torch.Tensor, propagation: str = "sample") -> torch.Tensor:
        horizon, rollouts, _ = actions.shape
        mujoco.mj_getState(self.env.model, self.env.data, self._state, _STATE)
        now = np.asarray(self.env._get_obs(), dtype=np.float32)
        if not np.allclose(start.cpu().numpy(), now[None], atol=1e-5):
            raise ValueError("start states differ from the simulator's current observation: "
                             "plan only from the env's current state")
        skip = self.env.frame_skip
        control = actions.permute(1, 0, 2).double().repeat_interleave(skip, 1).cpu().numpy()
        states, sensors = self.runner.rollout(self.model, self.datas if self.threads > 1 else self.datas[0],
                                              np.repeat(self._state[None], rollouts, 0), control)
        states, sensors = states[:, skip - 1::skip], sensors[:, skip - 1::skip]  # after each env step
        nq = self.model.nq
        obs = np.concatenate([states[..., 1:8], states[..., 1 + nq:8 + nq], sensors,
                              np.broadcast_to(now[GOAL], (*states.shape[:2], 3))], -1)
        obs = torch.as_tensor(obs, dtype=start.dtype).permute(1, 0, 2)
        return torch.cat([start[None], obs], 0)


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


def terms(obs: torch.Tensor, action: torch.Tensor) -> dict[str, float]:
    """The three summed terms of an episode's reward (``obs`` after each step ``[T, 23]``):
    :func:`~torchrl_cady.envs.pusher.pusher_reward` with the other two weights set to zero."""
    weights = {"near": (0.5, 0.0, 0.0), "dist": (0.0, 1.0, 0.0), "control": (0.0, 0.0, 0.1)}
    return {name: pusher_reward(None, action, obs, near_weight=near, dist_weight=dist, control_weight=control)
            .sum().item() for name, (near, dist, control) in weights.items()}


def object_goal_distance(obs: torch.Tensor) -> torch.Tensor:
    """The object's distance from the goal in observations ``[..., 23]``."""
    return (obs[..., OBJECT] - obs[..., GOAL]).norm(dim=-1)


def object_goal(obs: torch.Tensor) -> float:
    """The object's distance from the goal in one observation ``[23]``."""
    return object_goal_distance(obs).item()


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
    cfg = OmegaConf.create(ckpt["config"])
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
    cfg = OmegaConf.create(ckpt["config"])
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


def episode(planner_for, seed: int, steps: int, save: Path | None = None) -> dict:
    """One planned episode from env seed ``seed``: ``planner_for(env)`` returns the planner for
    that env and a function to call when the episode is over. Its return, terms, object-goal
    distances (``tip_object``, ``object_goal``: after every step), zero torques' return from the
    same start and the planner's ms per action."""
    env = PUSHER_TASK.make_env(seed=seed)
    planner, close = planner_for(env)
    try:
        zero = PUSHER_TASK.make_env(seed=seed)
        zero_td = zero.rollout(steps, lambda td: td.set("action", torch.zeros(7)), break_when_any_done=False)
        env.append_transform(planner.make_tensordict_primer())
        td = env.rollout(steps, planner, break_when_any_done=False)
    finally:
        close()
    if not torch.equal(td[0]["observation"], zero_td[0]["observation"]):
        raise RuntimeError(f"seed {seed}: the two rollouts did not start from the same state")
    if save is not None:  # the transitions, as plain tensors: torch.load(path, weights_only=True)
        save.mkdir(parents=True, exist_ok=True)
        torch.save({"observation": td["observation"], "action": td["action"],
                    "next": {"observation": td["next", "observation"], "reward": td["next", "reward"]}},
                   save / f"episode_{seed}.pt")
    first, after = td[0]["observation"], td["next", "observation"]
    reward = pusher_reward(td["observation"], td["action"], after)
    if not torch.allclose(reward, td["next", "reward"].squeeze(-1), atol=1e-4):
        raise RuntimeError("the planner's objective differs from the env's reward")
    return {"return": td["next", "reward"].sum().item(), "zero_action": zero_td["next", "reward"].sum().item(),
            **terms(after, td["action"]), "object_goal_start": object_goal(first), "object_goal_end": object_goal(after[-1]),
            "tip_object": [round(d, 4) for d in (after[:, TIP] - after[:, OBJECT]).norm(dim=-1).tolist()],
            "object_goal": [round(d, 4) for d in object_goal_distance(after).tolist()],
            "ms_per_action": planner.timings.mean_ms}


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=5, help="planned episodes (0: only --runs)")
    parser.add_argument("--seed", type=int, default=1_000_000, help="first env seed (the recipe's eval.seed)")
    parser.add_argument("--steps", type=int, default=100, help="steps per episode (Pusher-v5's 100)")
    for name in ("horizon", "population", "iterations"):
        parser.add_argument(f"--{name}", type=int, default=RECIPE_PLANNER[name], help="the recipe's by default")
    parser.add_argument("--noise-correlation", type=float, default=0.0,
                        help="the planner's noise_correlation (the recipe's default 0: independent steps)")
    parser.add_argument("--threads", type=int, default=2, help="MuJoCo rollout threads")
    parser.add_argument("--save", type=Path, default=None, help="write each planned episode's transitions here")
    parser.add_argument("--runs", nargs="*", default=[], type=Path,
                        help="Pusher recipe run folders whose training episodes to show beside (their checkpoints)")
    parser.add_argument("--refit-with", nargs=2, type=Path, default=None, metavar=("TRAIN", "TEST"),
                        help="saved episodes: refit each of --runs with TRAIN added, score both fits on TEST")
    parser.add_argument("--plan-seeds", nargs="+", type=int, default=[], metavar="SEED",
                        help="with --refit-with: each refitted f^D plans one episode from each of these env seeds; "
                             "with --handover: the episodes' env seeds")
    parser.add_argument("--handover", nargs="+", type=int, default=[], metavar="T",
                        help="with --runs and --plan-seeds: each run's f^D plans alone, then the first T actions "
                             "with the simulator after, and the other way round")
    parser.add_argument("--window", nargs=2, type=int, default=(11, 15), help="their trials, both ends included")
    parser.add_argument("--smoke", action="store_true", help="CI check: one 5-step episode, tiny planner")
    args = parser.parse_args(argv)
    for name, low in (("episodes", 0), ("steps", 1), ("horizon", 1), ("population", 2), ("iterations", 1),
                      ("threads", 1)):
        check_number(f"--{name}", getattr(args, name), low=low, integer=True)
    check_number("--noise-correlation", args.noise_correlation, low=0.0, high=1.0, high_open=True)
    if args.refit_with is not None and not args.runs:
        raise ValueError("--refit-with refits the models of --runs: give --runs DIR ... too")
    if args.plan_seeds and args.refit_with is None and not args.handover:
        raise ValueError("--plan-seeds plans with the refitted models of --refit-with or in --handover episodes: "
                         "give --refit-with TRAIN TEST or --handover T ... too")
    if args.handover and not (args.runs and args.plan_seeds):
        raise ValueError("--handover hands episodes between the f^D of --runs and the simulator, from the env seeds "
                         "of --plan-seeds: give --runs DIR ... and --plan-seeds SEED ... too")
    for seed in args.plan_seeds:
        check_number("--plan-seeds", seed, low=0, integer=True)
    for at in args.handover:
        check_number("--handover", at, low=0, integer=True)
    return args


def main(argv=None) -> dict:
    args = parse_args(argv)
    if args.smoke:
        args.episodes, args.steps, args.horizon, args.population, args.iterations, args.threads = 1, 5, 3, 16, 1, 1
    settings = {**RECIPE_PLANNER, "horizon": args.horizon, "population": args.population, "iterations": args.iterations,
                "noise_correlation": args.noise_correlation}
    torch.manual_seed(0)
    started = time.perf_counter()

    def simulator(env):  # the recipe's planner on the env's own simulator
        model = SimulatorModel(env.base_env._env.unwrapped, threads=args.threads)
        return CEMPlanner(model, pusher_reward, None, env.action_spec, **settings), model.close

    rows = []
    print(f"{'seed':>8} {'return':>8} {'near':>8} {'dist':>8} {'control':>8} {'obj-goal start':>15} "
          f"{'end':>6} {'zero torques':>13} {'ms/action':>10}")
    for k in range(args.episodes):
        seed = args.seed + k
        row = episode(simulator, seed, args.steps, args.save)
        rows.append(row)
        print(f"{seed:>8} {row['return']:>8.2f} {row['near']:>8.2f} {row['dist']:>8.2f} {row['control']:>8.2f} "
              f"{row['object_goal_start']:>15.3f} {row['object_goal_end']:>6.3f} {row['zero_action']:>13.2f} "
              f"{row['ms_per_action']:>10.0f}", flush=True)
    result = {
        "returns": [r["return"] for r in rows],
        "mean_return": float(np.mean([r["return"] for r in rows])) if rows else None,
        "zero_action_returns": [r["zero_action"] for r in rows],
        "terms": {t: [r[t] for r in rows] for t in ("near", "dist", "control")},
        "object_goal_start": [r["object_goal_start"] for r in rows],
        "object_goal_end": [r["object_goal_end"] for r in rows],
        "ms_per_action": float(np.median([r["ms_per_action"] for r in rows])) if rows else None,
        "settings": settings, "seconds": time.perf_counter() - started,
    }
    if rows:
        print(f"mean return {result['mean_return']:.2f} over {args.episodes} episode(s), "
              f"zero torques {np.mean(result['zero_action_returns']):.2f}")
    if args.runs:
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
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
