"""Evaluation after a planner trial: fixed-seed evaluation episodes and a rendered episode.

``eval/return`` and ``eval/success`` (:func:`evaluation_episodes`), the rendered final episode
(:func:`render_episode`, where MuJoCo finds an OpenGL backend: :func:`gl_backend`), and the recipe's
combination of the two (:func:`evaluate_planner`). Both leave the global RNG states as they found them.
"""
from __future__ import annotations

import os
import subprocess
import sys
import time
from functools import partial
from pathlib import Path

import torch
from torchrl.envs import SerialEnv, TransformedEnv

from run_folder import rng_state, set_rng_state
from torchrl_cady.envs import TaskSpec
from utils_cady_mbrl import log_video, seed_everything
from world_faults import FAULT_KEY, make_env

__all__ = ["evaluation_episodes", "gl_backend", "render_episode", "evaluate_planner"]


def evaluation_episodes(task: TaskSpec, planner, *, episodes: int, seed: int, max_steps: int, device="cpu") -> dict:
    """``eval/return`` (mean) and, where the task has a ``success_key``, ``eval/success`` (the mean
    of its value at each episode's last step) of ``episodes`` episodes with ``planner`` (a planner,
    or any TensorDict policy such as torchrl's ``RandomPolicy``).

    The episodes run side by side in one batched env (a ``SerialEnv``: one planner call per step
    plans every episode), from the env seeds ``seed, seed + 1, ...``; an episode that ends is
    reset and its continuation ignored. An episode cut by a fault of the world (``world_faults.py``)
    is scored up to its last finite step and counted in ``eval/nonfinite_episodes``. The planner's
    sampling is seeded from ``seed`` too, and the global RNG states are restored afterwards, so
    evaluating never changes the training run.
    ``episodes=0`` returns ``{}``.
    """
    if episodes <= 0:
        return {}
    state = rng_state()
    env = SerialEnv(episodes, partial(make_env, task, device=device))
    if hasattr(planner, "make_tensordict_primer"):  # the planner's warm-start plan, zeroed at each reset
        env = TransformedEnv(env, planner.make_tensordict_primer())
    try:
        seed_everything(seed)
        env.set_seed(seed)
        td = env.reset()
        returns, success = torch.zeros(episodes), torch.zeros(episodes)
        finished, cut = torch.zeros(episodes, dtype=torch.bool), torch.zeros(episodes, dtype=torch.bool)
        for t in range(max_steps):
            td, after = env.step_and_maybe_reset(planner(td))
            step = td["next"]
            ends = ~finished & (step["done"].reshape(episodes) | (t == max_steps - 1))
            fault = step[FAULT_KEY].reshape(episodes)
            returns += torch.where(finished | fault, 0.0, step["reward"].reshape(episodes).float())
            cut |= ~finished & fault
            if task.success_key is not None:
                success = torch.where(ends, step[task.success_key].reshape(episodes).float(), success)
            finished |= ends
            if finished.all():
                break
            td = after
    finally:
        env.close()
        set_rng_state(state)
    out = {"eval/return": returns.mean().item(), "eval/nonfinite_episodes": int(cut.sum())}
    if task.success_key is not None:
        out["eval/success"] = success.mean().item()
    return out


_GL_PROBE = "import mujoco; mujoco.Renderer(mujoco.MjModel.from_xml_string('<mujoco/>'), 8, 8).render()"


def gl_backend() -> str | None:
    """The OpenGL backend MuJoCo can render with here: ``MUJOCO_GL`` when set, else the first of
    ``egl`` and ``osmesa`` that renders a frame (each tried in a subprocess: a failed backend can
    leave the process unable to try another); ``None`` when none does."""
    candidates = [os.environ["MUJOCO_GL"]] if os.environ.get("MUJOCO_GL") else ["egl", "osmesa"]
    for backend in candidates:
        try:
            probe = subprocess.run([sys.executable, "-c", _GL_PROBE], env={**os.environ, "MUJOCO_GL": backend},
                                   capture_output=True, timeout=120)
        except (OSError, subprocess.TimeoutExpired):
            continue
        if probe.returncode == 0:
            return backend
    return None


def render_episode(task: TaskSpec, planner, path: Path, *, seed: int, max_steps: int, device="cpu",
                   max_frames: int = 200, size: int = 240) -> Path | None:
    """One episode with ``planner`` from env seed ``seed``, rendered into the GIF ``path``.

    At most ``max_frames`` frames (evenly spaced) of ``size`` x ``size`` pixels. RNG states are
    restored afterwards. Returns ``None``, after printing why, where MuJoCo has no OpenGL backend.
    """
    backend = gl_backend()
    if backend is None:
        print(f"rendering skipped: MuJoCo found no OpenGL backend (tried MUJOCO_GL={os.environ.get('MUJOCO_GL') or 'egl, osmesa'}); "
              f"install one (e.g. apt-get install libegl1 or libosmesa6) or set MUJOCO_GL")
        return None
    os.environ.setdefault("MUJOCO_GL", backend)
    from PIL import Image

    state = rng_state()
    env = make_env(task, device=device, from_pixels=True, pixels_only=False, width=size, height=size)
    env.append_transform(planner.make_tensordict_primer())
    try:
        seed_everything(seed)
        env.set_seed(seed)
        data = env.rollout(max_steps, planner, break_when_any_done=True)
    finally:
        env.close()
        set_rng_state(state)
    frames = torch.cat([data["pixels"][:1], data["next", "pixels"]]).cpu().numpy()
    keep = torch.linspace(0, len(frames) - 1, min(max_frames, len(frames))).round().long().unique().tolist()
    images = [Image.fromarray(frames[i]) for i in keep]
    images[0].save(path, save_all=True, append_images=images[1:], duration=40, loop=0)
    return path


def evaluate_planner(task: TaskSpec, planner, cfg, logger, trial: int, *, render_to: Path | None = None) -> dict:
    """The recipe's evaluation after a planner trial: ``cfg.eval.episodes`` episodes
    (:func:`evaluation_episodes`, timed as ``time/eval_s``) and, given ``render_to`` and
    ``cfg.eval.render``, one rendered episode (the first evaluation seed) saved there and logged."""
    options = {"episodes": 5, "seed": 1_000_000, "render": False, **(cfg.get("eval") or {})}  # configs from before eval
    kwargs = dict(seed=options["seed"], max_steps=cfg.task.max_steps, device=cfg.device)
    started = time.perf_counter()
    row = evaluation_episodes(task, planner, episodes=options["episodes"], **kwargs)
    row["time/eval_s"] = time.perf_counter() - started
    if render_to is not None and options["render"]:
        gif = render_episode(task, planner, render_to, **kwargs)
        if gif is not None:
            log_video(logger, "eval/video", gif, trial)
    return row
