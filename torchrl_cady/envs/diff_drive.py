"""Differential-drive wheeled robot (Jackal-like): waypoint missions, batched torch kinematics.

The paper's Jackal has the state ``[x, y, theta]`` and is commanded with a linear velocity
``v in [-1, 1]`` m/s and an angular velocity ``omega in [-pi/3, pi/3]`` rad/s. Its simulator
(Gazebo, Inspection World) is not available here, so this module is a kinematic stand-in:
unicycle kinematics integrated with explicit Euler at ``dt = 0.1`` s,

    x' = x + dt v cos(theta),   y' = y + dt v sin(theta),   theta' = theta + dt omega,

with two optional, default-off effects that make the dynamics harder to learn:

- *wheel slip*: a fraction of the commanded speeds is lost, ``v_eff = (1 - slip_v) v`` and
  ``omega_eff = (1 - slip_omega) omega`` (``slip`` is one fraction for both or a pair);
- *uneven terrain*: the linear speed is scaled by a smooth function of position,
  ``v_eff *= 1 - terrain * (1 + sin(2 pi x / L) sin(2 pi y / L)) / 2`` with wavelength ``L``
  (``terrain_speed_factor``), so the robot is slowed by up to ``terrain`` in patches. With
  terrain on, ``x`` and ``y`` become parents of ``dx`` and ``dy``
  (``diff_drive_true_graph(terrain=True)``).

**Heading is not wrapped in the state** (default ``wrap_theta=False``). A wrapped heading jumps
by ``2 pi`` whenever the robot turns through ``+-pi``, so the state delta a world model learns,
``d theta = dt omega``, would show rare ``+-2 pi`` outliers that a Gaussian delta model cannot
fit and that contradict the graph ``d theta <- omega``. The kinematics read ``theta`` only
through ``cos`` and ``sin``, so nothing is lost by keeping it continuous; ``wrap_angle``
maps it to ``[-pi, pi)`` for controllers and plots, and ``wrap_theta=True`` gives the wrapped
variant for those who want it.

**Missions and reward.** A mission (:class:`Mission`, :data:`MISSIONS`) is a start pose, a list
of waypoints visited in order, a reach radius and a time limit in steps. The observation is the
robot state only; the active waypoint lives in the env (and in ``info``). The reward of a step
is the negative Euclidean distance from the next position to the waypoint that was active
during the step (:func:`diff_drive_reward`); a waypoint is reached when the robot's true
position is within ``reach_radius`` of it, and the next one becomes active. The episode
terminates (success) when the last waypoint is reached and is truncated at the mission's
``max_steps``. ``info`` holds ``success``, ``waypoint_index`` (the active waypoint after the
step, equal to the number of waypoints once done), ``distance_travelled`` (path length in
metres), ``distance_to_waypoint`` and ``target`` (the active waypoint, the last one once done).

**Planner objective.** A planner scores imagined trajectories with
:class:`DiffDriveObjective`, a batched ``reward_fn(obs, action, next_obs)`` that reads the
active waypoint from its own ``index``. The env stays the source of truth: after each real
step, call ``objective.set_index(info["waypoint_index"])`` (with torchrl's ``GymEnv``,
``env.auto_register_info_dict()`` puts ``waypoint_index`` in the tensordict) or
``objective.update(next_obs)``, which advances by the same reach rule the env uses (on the
observation it is given, so under observation noise prefer the env's index).
``objective.termination`` is the matching ``termination_fn``.

This module is the single source of truth for the task: :class:`DiffDriveEnv` steps itself with
:func:`diff_drive_dynamics` and :func:`diff_drive_reward`, and the objective uses the same
reward and reach test.
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any, Sequence

import gymnasium
import numpy as np
import torch
from gymnasium import spaces

from .task import TaskSpec

__all__ = [
    "DIFF_DRIVE_ACTION_NAMES",
    "DIFF_DRIVE_DT",
    "DIFF_DRIVE_ENV_ID",
    "DIFF_DRIVE_TASK",
    "DIFF_DRIVE_STATE_NAMES",
    "MISSIONS",
    "OMEGA_MAX",
    "TERRAIN_WAVELENGTH",
    "V_MAX",
    "DiffDriveEnv",
    "DiffDriveObjective",
    "Mission",
    "diff_drive_dynamics",
    "diff_drive_reward",
    "diff_drive_true_graph",
    "plot_mission",
    "register_diff_drive",
    "terrain_speed_factor",
    "wrap_angle",
]

DIFF_DRIVE_ENV_ID = "torchrl_cady/DiffDrive-v0"
DIFF_DRIVE_DT = 0.1
V_MAX = 1.0
OMEGA_MAX = math.pi / 3
TERRAIN_WAVELENGTH = 4.0

DIFF_DRIVE_STATE_NAMES = ("x", "y", "theta")
DIFF_DRIVE_ACTION_NAMES = ("v", "omega")


@dataclasses.dataclass(frozen=True)
class Mission:
    """A waypoint mission: start pose, waypoints visited in order, reach radius, time limit.

    Args:
        waypoints: ``[(x, y), ...]`` in metres, at least one.
        start: the start pose ``(x, y, theta)``. Default the origin facing ``+x``.
        reach_radius: a waypoint is reached within this distance (metres). Default 0.3.
        max_steps: time limit in env steps (``dt`` each). Default 300.
        name: a label for plots.

    Example:
        >>> mission = Mission([(1.0, 0.0), (1.0, 1.0)], max_steps=50)
        >>> mission.waypoints, mission.start
        (((1.0, 0.0), (1.0, 1.0)), (0.0, 0.0, 0.0))
    """

    waypoints: Sequence[Sequence[float]]
    start: Sequence[float] = (0.0, 0.0, 0.0)
    reach_radius: float = 0.3
    max_steps: int = 300
    name: str = "custom"

    def __post_init__(self) -> None:
        waypoints = tuple((float(p[0]), float(p[1])) for p in self.waypoints)
        if not waypoints or any(len(p) != 2 for p in self.waypoints):
            raise ValueError(f"a mission needs at least one (x, y) waypoint, got {self.waypoints!r}")
        start = tuple(float(s) for s in self.start)
        if len(start) != 3:
            raise ValueError(f"start must be a pose (x, y, theta), got {self.start!r}")
        if not self.reach_radius > 0:
            raise ValueError(f"reach_radius must be positive, got {self.reach_radius}")
        if isinstance(self.max_steps, bool) or int(self.max_steps) != self.max_steps or self.max_steps < 1:
            raise ValueError(f"max_steps must be a positive integer, got {self.max_steps!r}")
        object.__setattr__(self, "waypoints", waypoints)
        object.__setattr__(self, "start", start)
        object.__setattr__(self, "reach_radius", float(self.reach_radius))
        object.__setattr__(self, "max_steps", int(self.max_steps))


MISSIONS: dict[str, Mission] = {
    # A 3 m square loop with 90-degree corners: about 12 m; a simple pursuit controller needs ~15 s
    # of the 30 s limit.
    "mission1": Mission(
        waypoints=((3.0, 0.0), (3.0, 3.0), (0.0, 3.0), (0.0, 0.0)),
        start=(0.0, 0.0, 0.0),
        reach_radius=0.3,
        max_steps=300,
        name="mission1",
    ),
    # A zigzag with hairpins (turns of ~110 to 180 degrees), a tighter reach radius and less time
    # to spare: about 25 m; the same controller needs ~35 s of the 45 s limit.
    "mission2": Mission(
        waypoints=((2.0, 1.5), (4.0, -1.5), (6.0, 1.5), (8.0, -1.5), (8.0, 1.5), (4.0, 0.0), (0.0, 1.0)),
        start=(0.0, 0.0, math.pi / 2),
        reach_radius=0.2,
        max_steps=450,
        name="mission2",
    ),
}


def wrap_angle(angle):
    """Map angles (float, numpy or torch) to ``[-pi, pi)``.

    Example:
        >>> round(wrap_angle(3 * math.pi / 2), 6)
        -1.570796
        >>> wrap_angle(torch.tensor([math.pi, -math.pi]))
        tensor([-3.1416, -3.1416])
    """
    return (angle + math.pi) % (2 * math.pi) - math.pi


def _slip_pair(slip) -> tuple[float, float]:
    if isinstance(slip, (int, float)):
        pair = (float(slip), float(slip))
    else:
        pair = tuple(float(s) for s in slip)
        if len(pair) != 2:
            raise ValueError(f"slip must be one fraction or a pair (v, omega), got {slip!r}")
    if not all(0.0 <= s <= 1.0 for s in pair):
        raise ValueError(f"slip fractions must lie in [0, 1], got {slip!r}")
    return pair


def terrain_speed_factor(
    x: torch.Tensor, y: torch.Tensor, terrain: float, wavelength: float = TERRAIN_WAVELENGTH
) -> torch.Tensor:
    """The factor in ``[1 - terrain, 1]`` that uneven terrain applies to the linear speed.

    ``1 - terrain * (1 + sin(2 pi x / L) sin(2 pi y / L)) / 2``: smooth, periodic patches of
    slow ground with wavelength ``L`` metres.

    Args:
        x, y: positions (any matching shapes).
        terrain: strength in ``[0, 1]``; 0 is flat ground (factor 1 everywhere).
        wavelength: period ``L`` of the pattern in metres.

    Example:
        >>> terrain_speed_factor(torch.tensor(0.0), torch.tensor(0.0), 0.4)
        tensor(0.8000)
        >>> round(float(terrain_speed_factor(torch.tensor(1.0), torch.tensor(1.0), 0.4)), 6)  # worst patch
        0.6
    """
    k = 2 * math.pi / wavelength
    bump = 0.5 * (1.0 + torch.sin(k * x) * torch.sin(k * y))
    return 1.0 - terrain * bump


def diff_drive_dynamics(
    obs: torch.Tensor,
    action: torch.Tensor,
    *,
    dt: float = DIFF_DRIVE_DT,
    slip: float | tuple[float, float] = 0.0,
    terrain: float = 0.0,
    terrain_wavelength: float = TERRAIN_WAVELENGTH,
    wrap_theta: bool = False,
) -> torch.Tensor:
    """One explicit-Euler step of the unicycle, batched over any leading dimensions.

    The commands are clipped to ``v in [-1, 1]``, ``omega in [-pi/3, pi/3]`` (actuator
    saturation), then reduced by wheel slip and terrain (see the module docstring). The
    position update uses the heading *before* the step. The dtype of ``obs`` is kept.

    Args:
        obs: state ``[..., 3]`` ordered ``[x, y, theta]``.
        action: ``[..., 2]`` ordered ``[v, omega]``.

    Keyword Args:
        dt: time step in seconds. Default 0.1.
        slip: fraction of the commanded speeds lost, one value or ``(v, omega)``. Default 0.
        terrain: terrain strength in ``[0, 1]`` (``terrain_speed_factor``). Default 0.
        terrain_wavelength: terrain period in metres.
        wrap_theta: wrap the next heading to ``[-pi, pi)``. Default False (continuous heading).

    Returns:
        the next state ``[..., 3]``.

    Example:
        >>> obs = torch.tensor([[0.0, 0.0, 0.0], [1.0, 2.0, math.pi]])
        >>> diff_drive_dynamics(obs, torch.tensor([[1.0, 0.5], [0.5, 0.0]]))
        tensor([[0.1000, 0.0000, 0.0500],
                [0.9500, 2.0000, 3.1416]])
        >>> diff_drive_dynamics(obs[:1], torch.tensor([[1.0, 0.0]]), slip=0.5)[0, 0]
        tensor(0.0500)
    """
    x, y, theta = obs.unbind(-1)
    action = action.to(obs.dtype)
    v = action[..., 0].clamp(-V_MAX, V_MAX)
    omega = action[..., 1].clamp(-OMEGA_MAX, OMEGA_MAX)
    slip_v, slip_omega = _slip_pair(slip)
    if slip_v:
        v = v * (1.0 - slip_v)
    if slip_omega:
        omega = omega * (1.0 - slip_omega)
    if terrain:
        v = v * terrain_speed_factor(x, y, terrain, terrain_wavelength)
    next_theta = theta + dt * omega
    if wrap_theta:
        next_theta = wrap_angle(next_theta)
    return torch.stack((x + dt * v * torch.cos(theta), y + dt * v * torch.sin(theta), next_theta), dim=-1)


def diff_drive_reward(
    obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor, target
) -> torch.Tensor:
    """Negative Euclidean distance from the next position to ``target``.

    Args:
        obs: state before the step ``[..., 3]`` (unused; kept for the common signature).
        action: action ``[..., 2]`` (unused).
        next_obs: state after the step ``[..., 3]``.
        target: the active waypoint ``[2]`` (or ``[..., 2]`` broadcasting with ``next_obs``).

    Returns:
        a float tensor ``[...]``.

    Example:
        >>> diff_drive_reward(None, None, torch.tensor([[0.0, 0.0, 0.0], [3.0, 4.0, 1.0]]), (0.0, 0.0))
        tensor([-0., -5.])
    """
    target = torch.as_tensor(target, dtype=next_obs.dtype, device=next_obs.device)
    return -torch.linalg.vector_norm(next_obs[..., :2] - target, dim=-1)


def _advance(xy: torch.Tensor, waypoints: torch.Tensor, index: int, radius: float) -> int:
    """The active waypoint index after the robot reaches ``xy`` (reach rule shared by env and objective)."""
    while index < len(waypoints) and float(torch.linalg.vector_norm(xy - waypoints[index])) <= radius:
        index += 1
    return index


def diff_drive_true_graph(*, terrain: bool = False) -> torch.Tensor:
    """Ground-truth parents of the state deltas, a bool mask ``[5, 3]`` indexed ``[input, output]``.

    Rows are the inputs ``x, y, theta, v, omega``; columns the deltas of ``x, y, theta``:
    ``dx <- theta, v``; ``dy <- theta, v``; ``d theta <- omega`` (5 of 15 edges). With uneven
    terrain the speed depends on the position, adding ``x, y -> dx, dy`` (9 edges). Slip scales
    the commands and changes no edge. With ``wrap_theta=True`` the ``d theta`` graph holds only
    away from the wrap.

    Args:
        terrain: the graph of the env with terrain on.

    Example:
        >>> graph = diff_drive_true_graph()
        >>> graph.int()
        tensor([[0, 0, 0],
                [0, 0, 0],
                [1, 1, 0],
                [1, 1, 0],
                [0, 0, 1]], dtype=torch.int32)
        >>> int(diff_drive_true_graph(terrain=True).sum())
        9
    """
    graph = torch.zeros(5, 3, dtype=torch.bool)
    graph[2, 0] = graph[3, 0] = True
    graph[2, 1] = graph[3, 1] = True
    graph[4, 2] = True
    if terrain:
        graph[0:2, 0:2] = True
    return graph


def _resolve_mission(mission: str | Mission) -> Mission:
    if isinstance(mission, Mission):
        return mission
    if mission not in MISSIONS:
        raise ValueError(f"unknown mission {mission!r}; known: {sorted(MISSIONS)}")
    return MISSIONS[mission]


class DiffDriveObjective:
    """The planner objective of a mission: ``-distance`` of ``next_obs`` to the active waypoint.

    A batched ``reward_fn(obs, action, next_obs) -> [...]`` for one env: it scores every
    imagined state against the waypoint ``waypoints[index]`` (the last one once the mission is
    done). Keep ``index`` in step with the env after every real step, with :meth:`set_index`
    (from ``info["waypoint_index"]``, the env's truth) or :meth:`update` (the env's reach rule
    applied to an observation). :meth:`termination` is the matching ``termination_fn``: true
    where the final waypoint is active and reached.

    Args:
        waypoints: ``[(x, y), ...]``, a mission name, or a :class:`Mission`.

    Keyword Args:
        reach_radius: reach distance; default the mission's (0.3 for plain waypoints).

    Example:
        >>> objective = DiffDriveObjective("mission1")
        >>> obs = torch.zeros(2, 3)
        >>> next_obs = diff_drive_dynamics(obs, torch.tensor([[1.0, 0.0], [-1.0, 0.0]]))
        >>> objective(obs, None, next_obs)  # towards (3, 0) scores higher than away from it
        tensor([-2.9000, -3.1000])
        >>> objective.update(torch.tensor([2.9, 0.1, 0.0])), objective.target.tolist()
        (1, [3.0, 3.0])
    """

    def __init__(self, waypoints: str | Mission | Sequence[Sequence[float]], *, reach_radius: float | None = None) -> None:
        if isinstance(waypoints, (str, Mission)):
            mission = _resolve_mission(waypoints)
            waypoints = mission.waypoints
            reach_radius = mission.reach_radius if reach_radius is None else reach_radius
        self.waypoints = torch.as_tensor(waypoints, dtype=torch.float32).reshape(-1, 2)
        if not len(self.waypoints):
            raise ValueError("the objective needs at least one waypoint")
        self.reach_radius = float(0.3 if reach_radius is None else reach_radius)
        self.index = 0

    @property
    def done(self) -> bool:
        """Whether every waypoint has been reached."""
        return self.index >= len(self.waypoints)

    @property
    def target(self) -> torch.Tensor:
        """The active waypoint ``[2]`` (the last one once done)."""
        return self.waypoints[min(self.index, len(self.waypoints) - 1)]

    def reset(self) -> DiffDriveObjective:
        """Make the first waypoint active again (call at every episode reset)."""
        self.index = 0
        return self

    def set_index(self, index) -> DiffDriveObjective:
        """Set the active waypoint, e.g. from the env's ``info["waypoint_index"]`` (int or tensor)."""
        index = int(torch.as_tensor(index).reshape(-1)[0]) if not isinstance(index, int) else index
        if not 0 <= index <= len(self.waypoints):
            raise ValueError(f"waypoint index must lie in [0, {len(self.waypoints)}], got {index}")
        self.index = index
        return self

    def advance(self) -> int:
        """Make the next waypoint active; returns the new index."""
        self.index = min(self.index + 1, len(self.waypoints))
        return self.index

    def update(self, obs: torch.Tensor) -> int:
        """Advance past every waypoint that ``obs`` ``[3]`` reaches, as the env does; returns the index."""
        xy = torch.as_tensor(obs, dtype=torch.float32).reshape(-1)[:2]
        self.index = _advance(xy, self.waypoints, self.index, self.reach_radius)
        return self.index

    def __call__(self, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        return diff_drive_reward(obs, action, next_obs, self.target.to(next_obs.device))

    def termination(self, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        """True where the final waypoint is active and ``next_obs`` reaches it (and on non-finite states)."""
        finite = torch.isfinite(next_obs).all(dim=-1)
        if self.index < len(self.waypoints) - 1:
            return ~finite
        reached = -self(obs, action, next_obs) <= self.reach_radius
        return reached | ~finite


class DiffDriveEnv(gymnasium.Env):
    """A differential-drive robot on a waypoint mission, for gymnasium 1.x.

    Observation ``[x, y, theta]`` (float32, unbounded; heading continuous unless
    ``wrap_theta``); action ``[v, omega]`` in ``[-1, 1] x [-pi/3, pi/3]``. Stepping calls
    :func:`diff_drive_dynamics` and :func:`diff_drive_reward` on float32 tensors. The env
    truncates at the mission's ``max_steps`` itself (``gymnasium.make`` adds no extra limit).
    See the module docstring for the reward, termination and ``info``.

    Args:
        mission: a name in :data:`MISSIONS` or a :class:`Mission`. Default ``"mission1"``.

    Keyword Args:
        waypoints, start, reach_radius, max_steps: override the mission's fields (custom
            waypoints make a custom mission).
        slip, terrain, terrain_wavelength, dt, wrap_theta: passed to :func:`diff_drive_dynamics`.
        reset_noise: half-width of a uniform perturbation of the start pose (each of x, y,
            theta) at reset, drawn from the env's seeded RNG. Default 0 (deterministic start).
        render_mode: ``None`` or ``"rgb_array"`` (top-down view of the mission and the path).

    Example:
        >>> env = DiffDriveEnv("mission1")
        >>> obs, info = env.reset(seed=0)
        >>> obs.tolist(), int(info["waypoint_index"]), info["target"].tolist()
        ([0.0, 0.0, 0.0], 0, [3.0, 0.0])
        >>> obs, reward, terminated, truncated, info = env.step(np.array([1.0, 0.0], np.float32))
        >>> round(reward, 4), terminated, truncated, round(float(info["distance_travelled"]), 4)
        (-2.9, False, False, 0.1)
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
        render_mode: str | None = None,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"unsupported render_mode {render_mode!r}")
        base = _resolve_mission(mission)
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
        self.render_mode = render_mode
        self.action_space = spaces.Box(
            np.array([-V_MAX, -OMEGA_MAX], np.float32), np.array([V_MAX, OMEGA_MAX], np.float32), dtype=np.float32
        )
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(3,), dtype=np.float32)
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

    def make_objective(self) -> DiffDriveObjective:
        """A :class:`DiffDriveObjective` for this env's mission, synced to its active waypoint."""
        objective = DiffDriveObjective(self.mission.waypoints, reach_radius=self.mission.reach_radius)
        return objective.set_index(self.waypoint_index)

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
        return state.copy(), self._info(distance)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        obs = torch.from_numpy(self._state)
        act = torch.as_tensor(np.asarray(action, dtype=np.float32).reshape(2))
        next_obs = diff_drive_dynamics(obs, act, **self.dynamics_kwargs)
        target = self._waypoints[min(self.waypoint_index, len(self._waypoints) - 1)]
        reward = float(diff_drive_reward(obs, act, next_obs, target))
        self.distance_travelled += float(torch.linalg.vector_norm(next_obs[:2] - obs[:2]))
        self.waypoint_index = _advance(next_obs[:2], self._waypoints, self.waypoint_index, self.mission.reach_radius)
        self.num_steps += 1
        terminated = self.waypoint_index >= len(self._waypoints)
        truncated = not terminated and self.num_steps >= self.mission.max_steps
        self._state = next_obs.numpy()
        self._path.append(self._state[:2].copy())
        distance = float(np.linalg.norm(self._state[:2] - self.target))
        return self._state.copy(), reward, terminated, truncated, self._info(distance)

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        from matplotlib.backends.backend_agg import FigureCanvasAgg

        figure = _mission_figure(self.trajectory, self.mission, pose=self._state, size=(4.0, 4.0), dpi=80)
        canvas = FigureCanvasAgg(figure)
        canvas.draw()
        return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def _mission_figure(trajectory_xy, mission: Mission, *, pose=None, title: str | None = None, size=(6.0, 6.0), dpi=100):
    """A matplotlib Figure (no pyplot, no global backend) with the mission and a path."""
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle

    figure = Figure(figsize=size, dpi=dpi)
    ax = figure.add_subplot()
    waypoints = np.asarray(mission.waypoints)
    ax.plot(waypoints[:, 0], waypoints[:, 1], ":", color="0.6", lw=1)
    for i, (wx, wy) in enumerate(waypoints):
        ax.add_patch(Circle((wx, wy), mission.reach_radius, color="tab:orange", alpha=0.3))
        ax.annotate(str(i + 1), (wx, wy), ha="center", va="center", fontsize=8)
    sx, sy, stheta = mission.start
    ax.annotate("", (sx + 0.5 * math.cos(stheta), sy + 0.5 * math.sin(stheta)), (sx, sy),
                arrowprops=dict(arrowstyle="->", color="tab:green"))
    ax.plot([sx], [sy], "o", color="tab:green", label="start")
    path = np.asarray(trajectory_xy, dtype=np.float64).reshape(-1, 2)
    if len(path):
        ax.plot(path[:, 0], path[:, 1], "-", color="tab:blue", lw=1.5, label="path")
    if pose is not None:
        ax.plot([pose[0]], [pose[1]], "s", color="tab:blue")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title if title is not None else mission.name)
    ax.legend(loc="best", fontsize=8)
    return figure


def plot_mission(trajectory_xy, mission: str | Mission, path: str | Path, *, title: str | None = None) -> Path:
    """Write a top-down PNG of a mission (start, numbered waypoints, reach circles) and a path.

    Uses matplotlib's Agg canvas directly, so it never touches pyplot or the global backend.

    Args:
        trajectory_xy: positions ``[T, 2]`` (or ``[T, 3]`` states; the first two columns are used),
            numpy, torch or nested lists.
        mission: a name in :data:`MISSIONS` or a :class:`Mission`.
        path: the PNG file to write (parent folders are created).

    Keyword Args:
        title: default the mission's name.

    Returns:
        the path written.

    Example:
        >>> import tempfile, os
        >>> out = plot_mission([[0.0, 0.0], [1.0, 0.5]], "mission1", os.path.join(tempfile.mkdtemp(), "m1.png"))
        >>> out.suffix, out.stat().st_size > 0
        ('.png', True)
    """
    if isinstance(trajectory_xy, torch.Tensor):
        trajectory_xy = trajectory_xy.detach().cpu().numpy()
    trajectory = np.asarray(trajectory_xy, dtype=np.float64)
    if trajectory.size and (trajectory.ndim != 2 or trajectory.shape[-1] < 2):
        raise ValueError(f"trajectory_xy must have shape [T, 2] (or [T, >= 2]), got {list(trajectory.shape)}")
    trajectory = trajectory[:, :2] if trajectory.size else np.zeros((0, 2))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _mission_figure(trajectory, _resolve_mission(mission), title=title).savefig(path, format="png")
    return path


def register_diff_drive() -> None:
    """Register :data:`DIFF_DRIVE_ENV_ID` with gymnasium; calling it again is harmless.

    No ``max_episode_steps``: each mission carries its own time limit, which the env applies.
    Keyword arguments of ``gymnasium.make`` reach :class:`DiffDriveEnv` (e.g. ``mission="mission2"``).

    Example:
        >>> register_diff_drive(); register_diff_drive()
        >>> gymnasium.make(DIFF_DRIVE_ENV_ID, mission="mission2").unwrapped.max_steps
        450
    """
    if DIFF_DRIVE_ENV_ID not in gymnasium.registry:
        gymnasium.register(id=DIFF_DRIVE_ENV_ID, entry_point="torchrl_cady.envs.diff_drive:DiffDriveEnv")


#: The wheeled robot as a task, for system identification (its waypoint objective is a mission's:
#: see :class:`DiffDriveObjective`): the registry's ``"diff_drive"``.
DIFF_DRIVE_TASK = TaskSpec(
    name="diff_drive", env_id=DIFF_DRIVE_ENV_ID, state_names=DIFF_DRIVE_STATE_NAMES,
    action_names=DIFF_DRIVE_ACTION_NAMES, true_graph=diff_drive_true_graph, preset="diff_drive",
)
