"""The planner with a perfect model: CEM on Pusher-v5's own MuJoCo simulator.

    python benchmarks/pusher_ceiling.py [--episodes 5] [--seed 1000000] [--horizon 25]
                                        [--population 500] [--iterations 5] [--threads 2] [--smoke]

What return does the recipe's planner reach on Pusher when the model is not the limit? The world
model here is the simulator itself (:class:`SimulatorModel`): every candidate sequence is rolled
out by MuJoCo (``mujoco.rollout``, ``--threads`` threads) from the live env's full physics
state, object velocity included (the observation lacks it), and scored with the planner's own
objective (:func:`~torchrl_cady.envs.pusher.pusher_reward`). Everything else is the recipe's
Pusher planner: :class:`~torchrl_cady.planners.CEMPlanner` with the settings of
``recipes/config/pusher.yaml`` (:func:`recipe_planner`, read from the composed config), run as
a TorchRL policy by ``env.rollout`` on the task's env. The episodes start from the recipe's
evaluation seeds (``eval.seed``, 1000000, 1000001, ...), so the figures sit beside a run's
``eval/return``. What recipe runs did on Pusher, read from their folders: ``benchmarks/pusher_runs.py``.

Reported per episode: the return, its three terms (``-0.5 sum ||obj - tip||``, ``-sum ||obj -
goal||``, ``-0.1 sum ||a||^2``), the object-goal distance at the start and the end, and beside
it the return of zero torques from the same start. The last line is one JSON object:
``returns``, ``mean_return``, ``zero_action_returns``, ``terms`` (``near``, ``dist``,
``control``: one list each), ``object_goal_start``, ``object_goal_end``, ``ms_per_action``,
``settings`` and ``seconds``. About 2.5 s per action on 2 threads here: 4-5 minutes an episode.

``--save DIR`` writes each planned episode's transitions to ``DIR/episode_<seed>.pt`` (plain
tensors, ``torch.load(path, weights_only=True)``), data rich in pushes to fit a model on.

``--smoke`` (CI): one 5-step episode at horizon 3, population 16, 1 iteration, 1 thread.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from functools import cache
from pathlib import Path

import mujoco
import mujoco.rollout
import numpy as np
import torch
from torch import nn

from torchrl_cady.checks import check_number
from torchrl_cady.envs.pusher import PUSHER_STATE_NAMES, PUSHER_TASK, pusher_reward
from torchrl_cady.planners import CEMPlanner

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))
import utils_cady_mbrl as U  # noqa: E402  (the recipe's config)

__all__ = ["PLANNER_KEYS", "SimulatorModel", "episode", "main", "recipe_planner", "terms"]

_STATE = mujoco.mjtState.mjSTATE_FULLPHYSICS


def _entries(prefix: str) -> slice:
    """The observation's entries named ``<prefix>x``, ``<prefix>y``, ``<prefix>z``."""
    index = [i for i, name in enumerate(PUSHER_STATE_NAMES) if name.startswith(prefix)]
    return slice(index[0], index[-1] + 1)


TIP, OBJECT, GOAL = _entries("tip_"), _entries("obj_"), _entries("goal_")  # fingertip, object, goal positions
#: The recipe's planner settings the ceiling plans with.
PLANNER_KEYS = ("horizon", "population", "iterations", "elite_ratio", "alpha", "particles")


@cache
def recipe_planner() -> dict:
    """The :data:`PLANNER_KEYS` settings of the recipe's Pusher config (``recipes/config/pusher.yaml``)."""
    planner = U.compose_recipe("pusher", []).planner
    return {key: planner[key] for key in PLANNER_KEYS}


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
    parser.add_argument("--episodes", type=int, default=5, help="planned episodes")
    parser.add_argument("--seed", type=int, default=1_000_000, help="first env seed (the recipe's eval.seed)")
    parser.add_argument("--steps", type=int, default=100, help="steps per episode (Pusher-v5's 100)")
    for name in ("horizon", "population", "iterations"):
        parser.add_argument(f"--{name}", type=int, default=None, help="the recipe's by default")
    parser.add_argument("--noise-correlation", type=float, default=0.0,
                        help="the planner's noise_correlation (the recipe's default 0: independent steps)")
    parser.add_argument("--threads", type=int, default=2, help="MuJoCo rollout threads")
    parser.add_argument("--save", type=Path, default=None, help="write each planned episode's transitions here")
    parser.add_argument("--smoke", action="store_true", help="CI check: one 5-step episode, tiny planner")
    args = parser.parse_args(argv)
    for name in ("horizon", "population", "iterations"):
        if getattr(args, name) is None:
            setattr(args, name, recipe_planner()[name])
    for name, low in (("episodes", 0), ("steps", 1), ("horizon", 1), ("population", 2), ("iterations", 1),
                      ("threads", 1)):
        check_number(f"--{name}", getattr(args, name), low=low, integer=True)
    check_number("--noise-correlation", args.noise_correlation, low=0.0, high=1.0, high_open=True)
    return args


def main(argv=None) -> dict:
    args = parse_args(argv)
    if args.smoke:
        args.episodes, args.steps, args.horizon, args.population, args.iterations, args.threads = 1, 5, 3, 16, 1, 1
    settings = {**recipe_planner(), "horizon": args.horizon, "population": args.population, "iterations": args.iterations,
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
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
