"""The wheeled robot as a gymnasium env (``torchrl_cady/DiffDrive-v0``) and as a torchrl env.

The episode terminates (success) when the last waypoint is reached and is truncated at the
mission's ``max_steps``. ``info`` holds ``success``, ``waypoint_index`` (the active waypoint after
the step, the number of waypoints once done), ``distance_travelled`` (metres),
``distance_to_waypoint`` and ``target`` (the active waypoint, the last one once done).
"""
from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import gymnasium
import numpy as np
import torch
from gymnasium import spaces
from torchrl.envs import GymEnv

from .dynamics import (DIFF_DRIVE_DT, DIFF_DRIVE_STATE_NAMES, OMEGA_MAX, TERRAIN_WAVELENGTH, V_MAX, _slip_pair,
                       diff_drive_dynamics)
from .missions import Mission, next_waypoint, resolve_mission
from .objective import DIFF_DRIVE_TARGET_NAMES, diff_drive_reward
from .render import mission_figure

__all__ = ["DIFF_DRIVE_ENV_ID", "DiffDriveEnv", "make_mission_env", "register_diff_drive"]

DIFF_DRIVE_ENV_ID = "torchrl_cady/DiffDrive-v0"


class DiffDriveEnv(gymnasium.Env):
    """A differential-drive robot on a waypoint mission, for gymnasium 1.x.

    Observation ``[x, y, theta]`` (float32, unbounded; heading continuous unless
    ``wrap_theta``), followed by ``[target_x, target_y, target_final]`` with ``observe_target``;
    action ``[v, omega]`` in ``[-1, 1] x [-pi/3, pi/3]``. Stepping calls
    :func:`diff_drive_dynamics` and :func:`diff_drive_reward` on float32 tensors. The env
    truncates at the mission's ``max_steps`` itself (``gymnasium.make`` adds no extra limit).
    See the module docstring for the termination and ``info``, :func:`~torchrl_cady.envs.diff_drive.diff_drive_reward`
    for the reward.

    Args:
        mission: a name in :data:`MISSIONS` or a :class:`Mission`. Default ``"mission1"``.

    Keyword Args:
        waypoints, start, reach_radius, max_steps: override the mission's fields (custom
            waypoints make a custom mission).
        slip, terrain, terrain_wavelength, dt, wrap_theta: passed to :func:`diff_drive_dynamics`.
        reset_noise: half-width of a uniform perturbation of the start pose (each of x, y,
            theta) at reset, drawn from the env's seeded RNG. Default 0 (deterministic start).
        observe_target: append the active waypoint and the final-waypoint flag to the
            observation (:data:`DIFF_DRIVE_TARGET_NAMES`). Default False.
        render_mode: ``None`` or ``"rgb_array"`` (top-down view of the mission and the path).

    Example:
        >>> env = DiffDriveEnv("mission1")
        >>> obs, info = env.reset(seed=0)
        >>> obs.tolist(), int(info["waypoint_index"]), info["target"].tolist()
        ([0.0, 0.0, 0.0], 0, [3.0, 0.0])
        >>> obs, reward, terminated, truncated, info = env.step(np.array([1.0, 0.0], np.float32))
        >>> round(reward, 4), terminated, truncated, round(float(info["distance_travelled"]), 4)
        (-2.9, False, False, 0.1)
        >>> DiffDriveEnv("mission1", observe_target=True).reset(seed=0)[0].tolist()
        [0.0, 0.0, 0.0, 3.0, 0.0, 0.0]
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        mission: str | Mission = "mission1",
        *,
        waypoints: Sequence[Sequence[float]] | None = None,
        start: Sequence[float] | None = None,
        reach_radius: float | None = None,
        max_steps: int | None = None,
        slip: float | tuple[float, float] = 0.0,
        terrain: float = 0.0,
        terrain_wavelength: float = TERRAIN_WAVELENGTH,
        dt: float = DIFF_DRIVE_DT,
        wrap_theta: bool = False,
        reset_noise: float = 0.0,
        observe_target: bool = False,
        render_mode: str | None = None,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"unsupported render_mode {render_mode!r}")
        base = resolve_mission(mission)
        overrides = {
            k: v
            for k, v in dict(waypoints=waypoints, start=start, reach_radius=reach_radius, max_steps=max_steps).items()
            if v is not None
        }
        if waypoints is not None:
            overrides["name"] = "custom"
        self.mission = dataclasses.replace(base, **overrides) if overrides else base
        _slip_pair(slip)
        if not 0.0 <= terrain <= 1.0:
            raise ValueError(f"terrain must lie in [0, 1], got {terrain}")
        if not dt > 0:
            raise ValueError(f"dt must be positive, got {dt}")
        self.dynamics_kwargs = dict(
            dt=float(dt), slip=slip, terrain=float(terrain), terrain_wavelength=float(terrain_wavelength),
            wrap_theta=bool(wrap_theta),
        )
        self.reset_noise = float(reset_noise)
        self.observe_target = bool(observe_target)
        self.render_mode = render_mode
        self.action_space = spaces.Box(
            np.array([-V_MAX, -OMEGA_MAX], np.float32), np.array([V_MAX, OMEGA_MAX], np.float32), dtype=np.float32
        )
        obs_dim = len(DIFF_DRIVE_STATE_NAMES) + (len(DIFF_DRIVE_TARGET_NAMES) if self.observe_target else 0)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(obs_dim,), dtype=np.float32)
        self._waypoints = torch.tensor(self.mission.waypoints, dtype=torch.float32)
        self._state: np.ndarray | None = None
        self.waypoint_index = 0
        self.num_steps = 0
        self.distance_travelled = 0.0
        self._path: list[np.ndarray] = []

    @property
    def max_steps(self) -> int:
        """The mission's time limit in steps."""
        return self.mission.max_steps

    @property
    def target(self) -> np.ndarray:
        """The active waypoint ``[2]`` (the last one once the mission is done)."""
        return self._waypoints[min(self.waypoint_index, len(self._waypoints) - 1)].numpy().copy()

    @property
    def trajectory(self) -> np.ndarray:
        """The true positions visited since reset, ``[steps + 1, 2]``."""
        return np.stack(self._path) if self._path else np.zeros((0, 2), np.float32)

    def _observation(self) -> np.ndarray:
        if not self.observe_target:
            return self._state.copy()
        final = np.float32(self.waypoint_index >= len(self._waypoints) - 1)
        return np.concatenate([self._state, self.target, [final]]).astype(np.float32)

    def _info(self, distance: float) -> dict[str, Any]:
        # numpy scalars, so that torchrl's info reader (env.auto_register_info_dict()) can read them
        return {
            "success": np.bool_(self.waypoint_index >= len(self._waypoints)),
            "waypoint_index": np.int64(self.waypoint_index),
            "distance_travelled": np.float32(self.distance_travelled),
            "distance_to_waypoint": np.float32(distance),
            "target": self.target,
        }

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        state = np.array(self.mission.start, dtype=np.float32)
        if self.reset_noise:
            state += self.np_random.uniform(-self.reset_noise, self.reset_noise, size=3).astype(np.float32)
        self._state = state
        self.waypoint_index, self.num_steps, self.distance_travelled = 0, 0, 0.0
        self._path = [state[:2].copy()]
        distance = float(np.linalg.norm(state[:2] - self.target))
        return self._observation(), self._info(distance)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        obs = torch.from_numpy(self._state)
        act = torch.as_tensor(np.asarray(action, dtype=np.float32).reshape(2))
        next_obs = diff_drive_dynamics(obs, act, **self.dynamics_kwargs)
        target = self._waypoints[min(self.waypoint_index, len(self._waypoints) - 1)]
        reward = float(diff_drive_reward(obs, act, next_obs, target))
        self.distance_travelled += float(torch.linalg.vector_norm(next_obs[:2] - obs[:2]))
        self.waypoint_index = next_waypoint(next_obs[:2], self._waypoints, self.waypoint_index, self.mission.reach_radius)
        self.num_steps += 1
        terminated = self.waypoint_index >= len(self._waypoints)
        truncated = not terminated and self.num_steps >= self.mission.max_steps
        self._state = next_obs.numpy()
        self._path.append(self._state[:2].copy())
        distance = float(np.linalg.norm(self._state[:2] - self.target))
        return self._observation(), reward, terminated, truncated, self._info(distance)

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        from matplotlib.backends.backend_agg import FigureCanvasAgg

        figure = mission_figure(self.trajectory, self.mission, pose=self._state, size=(4.0, 4.0), dpi=80)
        canvas = FigureCanvasAgg(figure)
        canvas.draw()
        return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def register_diff_drive() -> None:
    """Register :data:`DIFF_DRIVE_ENV_ID` with gymnasium; calling it again is harmless.

    No ``max_episode_steps``: each mission carries its own time limit, which the env applies.
    Keyword arguments of ``gymnasium.make`` reach :class:`DiffDriveEnv` (e.g. ``mission="mission2"``).

    Returns:
        None.

    Example:
        >>> register_diff_drive(); register_diff_drive()
        >>> gymnasium.make(DIFF_DRIVE_ENV_ID, mission="mission2").unwrapped.max_steps
        450
    """
    if DIFF_DRIVE_ENV_ID not in gymnasium.registry:
        gymnasium.register(id=DIFF_DRIVE_ENV_ID, entry_point="torchrl_cady.envs.diff_drive:DiffDriveEnv")


def make_mission_env(
    mission: str | Mission = "mission1", *, device: str | torch.device = "cpu", **env_kwargs
) -> GymEnv:
    """The torchrl env of a mission, with the ``info`` entries (``success``, ``waypoint_index``,
    ``distance_travelled``, ``distance_to_waypoint``, ``target``) in every tensordict.

    Args:
        mission: a name in :data:`MISSIONS` or a :class:`Mission`.

    Keyword Args:
        device: the env's device.
        **env_kwargs: further keywords of :class:`DiffDriveEnv` (``observe_target``, ``slip``...).

    Returns:
        a :class:`~torchrl.envs.GymEnv` of :class:`DiffDriveEnv`.

    Example:
        >>> env = make_mission_env("mission1", observe_target=True)
        >>> rollout = env.rollout(2)
        >>> rollout["observation"].shape, rollout["next", "waypoint_index"].tolist()
        (torch.Size([2, 6]), [0, 0])
    """
    register_diff_drive()
    env = GymEnv(DIFF_DRIVE_ENV_ID, mission=mission, device=device, **env_kwargs)
    env.auto_register_info_dict()
    return env
