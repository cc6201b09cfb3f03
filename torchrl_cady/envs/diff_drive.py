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

**Missions and reward.** A mission (:class:`Mission`, :data:`MISSIONS`, :func:`random_mission`)
is a start pose, a list of waypoints visited in order, a reach radius and a time limit in steps.
The reward of a step is the negative Euclidean distance from the next position to the waypoint
that was active during the step (:func:`diff_drive_reward`); a waypoint is reached when the
robot's true position is within ``reach_radius`` of it, and the next one becomes active. The
episode terminates (success) when the last waypoint is reached and is truncated at the mission's
``max_steps``. ``info`` holds ``success``, ``waypoint_index`` (the active waypoint after the
step, equal to the number of waypoints once done), ``distance_travelled`` (path length in
metres), ``distance_to_waypoint`` and ``target`` (the active waypoint, the last one once done);
:func:`make_mission_env` is the torchrl env with these entries in every tensordict.

**The active waypoint as data.** By default the observation is the robot state ``[x, y,
theta]``. With ``observe_target=True`` it is ``[x, y, theta, target_x, target_y,
target_final]``: the active waypoint and a flag that it is the last one
(:data:`DIFF_DRIVE_TARGET_NAMES`). The target entries are not part of the modelled state nor of
the true graph: a world model passes them through unchanged, as it does Pusher's goal
(:func:`diff_drive_mission_task` is the task, whose ``wrap_model`` gives a
:class:`~torchrl_cady.world_models.PartialStateModel`). A planner then scores imagined
trajectories with pure batched functions of the observation: :func:`diff_drive_target_reward`
and :func:`diff_drive_target_termination` (the final waypoint active and reached), equal to the
env's own reward and termination step by step. Every state of an imagined trajectory carries the
waypoint active at planning time, as a planner that re-plans every step wants.
(:class:`DiffDriveObjective`, which kept the active waypoint as mutable state synced from the
env, is deprecated.)

This module is the single source of truth for the task: :class:`DiffDriveEnv` steps itself with
:func:`diff_drive_dynamics` and :func:`diff_drive_reward`, the target reward and termination use
the same reward and reach test, and :class:`DiffDriveKinematics` is the same dynamics as a
(perfect) world model. :class:`PurePursuit` is a simple noisy controller that collects data.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import warnings
from pathlib import Path
from typing import Any, Sequence

import gymnasium
import numpy as np
import torch
from gymnasium import spaces
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs import GymEnv

from ..world_models.base import WorldModelBase
from .task import TaskSpec

__all__ = [
    "DIFF_DRIVE_ACTION_NAMES",
    "DIFF_DRIVE_DT",
    "DIFF_DRIVE_ENV_ID",
    "DIFF_DRIVE_TASK",
    "DIFF_DRIVE_STATE_NAMES",
    "DIFF_DRIVE_TARGET_NAMES",
    "MISSIONS",
    "OMEGA_MAX",
    "TERRAIN_WAVELENGTH",
    "V_MAX",
    "DiffDriveEnv",
    "DiffDriveKinematics",
    "DiffDriveObjective",
    "Mission",
    "PurePursuit",
    "diff_drive_dynamics",
    "diff_drive_mission_task",
    "diff_drive_reward",
    "diff_drive_target_reward",
    "diff_drive_target_termination",
    "diff_drive_true_graph",
    "make_mission_env",
    "plot_mission",
    "random_mission",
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
#: The entries ``observe_target=True`` appends to the state: the active waypoint and whether it is
#: the last one (1.0) or not (0.0).
DIFF_DRIVE_TARGET_NAMES = ("target_x", "target_y", "target_final")
_TARGET, _FINAL = slice(3, 5), 5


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


def random_mission(
    seed: int, *, waypoints: int, arena: float, min_gap: float, reach_radius: float = 0.3, max_steps: int = 300
) -> Mission:
    """A random mission: waypoints uniform in ``[-arena, arena]^2``, each at least ``min_gap`` from
    the previous one; the start at the origin with a uniform heading (so data covers every heading).

    Args:
        seed: seed of the mission's own generator (the same seed gives the same mission).

    Keyword Args:
        waypoints: how many waypoints.
        arena: half-width of the square the waypoints lie in, metres.
        min_gap: the least distance between consecutive waypoints (the first from the origin).
        reach_radius, max_steps: as in :class:`Mission`.

    Example:
        >>> mission = random_mission(0, waypoints=3, arena=2.0, min_gap=1.0)
        >>> len(mission.waypoints), mission.name, mission == random_mission(0, waypoints=3, arena=2.0, min_gap=1.0)
        (3, 'random0', True)
    """
    g = torch.Generator().manual_seed(seed)
    points, last = [], torch.zeros(2)
    while len(points) < waypoints:
        p = (torch.rand(2, generator=g) * 2 - 1) * arena
        if float((p - last).norm()) >= min_gap:
            points.append(tuple(p.tolist()))
            last = p
    heading = float((torch.rand((), generator=g) * 2 - 1) * math.pi)
    return Mission(points, start=(0.0, 0.0, heading), reach_radius=reach_radius, max_steps=max_steps,
                   name=f"random{seed}")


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


def _check_target_observation(obs: torch.Tensor, name: str) -> None:
    if obs.shape[-1] != len(DIFF_DRIVE_STATE_NAMES) + len(DIFF_DRIVE_TARGET_NAMES):
        raise ValueError(
            f"{name} must end in dimension 6, [x, y, theta, target_x, target_y, target_final], got shape "
            f"{list(obs.shape)}: make the env with observe_target=True"
        )


def diff_drive_target_reward(obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    """The env's reward from observations that carry the target: ``-||next_xy - target||`` with the
    target that ``obs`` observes (the waypoint active during the step).

    Args:
        obs: observation before the step ``[..., 6]`` of ``DiffDriveEnv(observe_target=True)``.
        action: action ``[..., 2]`` (unused; kept for the common signature).
        next_obs: observation after the step ``[..., 6]``; only its position is read.

    Returns:
        a float tensor ``[...]``.

    Example:
        >>> obs = torch.tensor([[0.0, 0.0, 0.0, 3.0, 4.0, 0.0]])
        >>> diff_drive_target_reward(obs, None, obs)
        tensor([-5.])
    """
    _check_target_observation(obs, "obs")
    return diff_drive_reward(obs, action, next_obs, obs[..., _TARGET])


def diff_drive_target_termination(
    obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor, *, reach_radius: float
) -> torch.Tensor:
    """The env's termination from observations that carry the target: true where ``obs`` observes
    the final waypoint and ``next_obs`` is within ``reach_radius`` of it, and where ``next_obs`` is
    not finite (a diverged imagined state).

    ``reach_radius`` is the mission's: bind it with ``functools.partial`` (as
    :func:`diff_drive_mission_task` does) to get a ``termination_fn(obs, action, next_obs)``. A step
    that reaches the last two waypoints at once (waypoints closer together than the reach radius)
    terminates the env but not this function, which sees only the active one.

    Args:
        obs: observation before the step ``[..., 6]`` of ``DiffDriveEnv(observe_target=True)``.
        action: action ``[..., 2]`` (unused; kept for the common signature).
        next_obs: observation after the step ``[..., 6]``.

    Keyword Args:
        reach_radius: the mission's reach radius in metres.

    Returns:
        a bool tensor ``[...]``.

    Example:
        >>> obs = torch.tensor([[0.0, 0.0, 0.0, 1.0, 0.0, 1.0], [0.0, 0.0, 0.0, 1.0, 0.0, 0.0]])
        >>> next_obs = obs.clone()
        >>> next_obs[:, 0] = 0.8  # 0.2 m from the target
        >>> diff_drive_target_termination(obs, None, next_obs, reach_radius=0.3)  # only the final one ends
        tensor([ True, False])
    """
    _check_target_observation(obs, "obs")
    finite = torch.isfinite(next_obs).all(dim=-1)
    reached = torch.linalg.vector_norm(next_obs[..., :2] - obs[..., _TARGET], dim=-1) <= reach_radius
    return (reached & (obs[..., _FINAL] > 0.5)) | ~finite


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


_OBJECTIVE_DEPRECATED = (
    "is deprecated: make the env with observe_target=True (or use diff_drive_mission_task) and plan with "
    "diff_drive_target_reward and diff_drive_target_termination"
)


class DiffDriveObjective:
    """The planner objective of a mission: ``-distance`` of ``next_obs`` to the active waypoint.

    .. deprecated::
        It keeps the active waypoint as mutable state that must be synced with the env. Observe the
        waypoint instead (``DiffDriveEnv(observe_target=True)``, or the task
        :func:`diff_drive_mission_task`) and plan with the pure functions
        :func:`diff_drive_target_reward` and :func:`diff_drive_target_termination`.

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

    def __init__(
        self, waypoints: str | Mission | Sequence[Sequence[float]], *, reach_radius: float | None = None
    ) -> None:
        warnings.warn(f"DiffDriveObjective {_OBJECTIVE_DEPRECATED}", DeprecationWarning, stacklevel=2)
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
    ``wrap_theta``), followed by ``[target_x, target_y, target_final]`` with ``observe_target``;
    action ``[v, omega]`` in ``[-1, 1] x [-pi/3, pi/3]``. Stepping calls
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

    def make_objective(self) -> DiffDriveObjective:
        """A :class:`DiffDriveObjective` for this env's mission, synced to its active waypoint.

        Deprecated with :class:`DiffDriveObjective`: use ``observe_target=True`` and
        :func:`diff_drive_target_reward` / :func:`diff_drive_target_termination`.
        """
        warnings.warn(f"DiffDriveEnv.make_objective {_OBJECTIVE_DEPRECATED}", DeprecationWarning, stacklevel=2)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            objective = DiffDriveObjective(self.mission.waypoints, reach_radius=self.mission.reach_radius)
        return objective.set_index(self.waypoint_index)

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
        self.waypoint_index = _advance(next_obs[:2], self._waypoints, self.waypoint_index, self.mission.reach_radius)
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


#: The wheeled robot as a task, for system identification (the state is observed; a mission with its
#: objective is :func:`diff_drive_mission_task`): the registry's ``"diff_drive"``.
DIFF_DRIVE_TASK = TaskSpec(
    name="diff_drive", env_id=DIFF_DRIVE_ENV_ID, state_names=DIFF_DRIVE_STATE_NAMES,
    action_names=DIFF_DRIVE_ACTION_NAMES, true_graph=diff_drive_true_graph, preset="diff_drive",
)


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


def diff_drive_mission_task(mission: str | Mission = "mission1", **env_kwargs) -> TaskSpec:
    """The wheeled robot on one mission, as a task a planner can be scored on.

    The observation carries the active waypoint (``observe_target=True``): the modelled state is
    ``x, y, theta`` and the target entries are passed through (``task.wrap_model(model)`` is a
    :class:`~torchrl_cady.world_models.PartialStateModel`). The objective is
    :func:`diff_drive_target_reward` and :func:`diff_drive_target_termination` at the mission's
    reach radius; ``info`` is in every tensordict (:func:`make_mission_env`).

    Args:
        mission: a name in :data:`MISSIONS` or a :class:`Mission`.
        **env_kwargs: further keywords of :class:`DiffDriveEnv` (``terrain`` also sets the graph).

    Example:
        >>> task = diff_drive_mission_task("mission2")
        >>> task.modelled_index, task.termination_fn.keywords
        ((0, 1, 2), {'reach_radius': 0.2})
        >>> task.make_env(seed=0).observation_spec["observation"].shape
        torch.Size([6])
    """
    mission = _resolve_mission(mission)
    return TaskSpec(
        name=f"diff_drive_{mission.name}", env_id=None, make_base_env=make_mission_env,
        env_kwargs=dict(mission=mission, **env_kwargs, observe_target=True),
        state_names=DIFF_DRIVE_STATE_NAMES, action_names=DIFF_DRIVE_ACTION_NAMES,
        observation_names=DIFF_DRIVE_STATE_NAMES + DIFF_DRIVE_TARGET_NAMES,
        reward_fn=diff_drive_target_reward,
        termination_fn=functools.partial(diff_drive_target_termination, reach_radius=mission.reach_radius),
        true_graph=functools.partial(diff_drive_true_graph, terrain=bool(env_kwargs.get("terrain"))),
        success_key="success", preset="diff_drive",
    )


class DiffDriveKinematics(WorldModelBase):
    """The env's own kinematics as a world model: a perfect model, for reference.

    :meth:`predict` steps ``x, y, theta`` with :func:`diff_drive_dynamics` and copies every further
    entry of the observation (the observed target, with ``observe_target=True``); its predictive
    std is zero. A TensorDict module with the keys of
    :class:`~torchrl_cady.world_models.GaussianWorldModel`.

    Keyword Args:
        observe_target: observations of ``DiffDriveEnv(observe_target=True)`` (6 entries) rather
            than the state (3).
        **dynamics: keywords of :func:`diff_drive_dynamics` (``dt``, ``slip``, ``terrain``...),
            to match the env's.

    Example:
        >>> model = DiffDriveKinematics(observe_target=True)
        >>> obs = torch.tensor([[0.0, 0.0, 0.0, 3.0, 0.0, 0.0]])
        >>> next_obs, loc, scale = model.predict(obs, torch.tensor([[1.0, 0.0]]))
        >>> next_obs
        tensor([[0.1000, 0.0000, 0.0000, 3.0000, 0.0000, 0.0000]])
        >>> float(scale.abs().sum()), model.state_dim
        (0.0, 6)
    """

    def __init__(self, *, observe_target: bool = False, **dynamics) -> None:
        super().__init__()
        self.state_dim = len(DIFF_DRIVE_STATE_NAMES) + (len(DIFF_DRIVE_TARGET_NAMES) if observe_target else 0)
        self.action_dim = len(DIFF_DRIVE_ACTION_NAMES)
        self.dynamics = dynamics
        self.obs_key, self.action_key = "observation", "action"
        self.in_keys = [self.obs_key, self.action_key]
        self.out_keys = [("next", "observation"), ("next", "observation_loc"), ("next", "observation_scale")]

    def predict(self, obs, action, mask=None, *, generator=None):
        """``(next_obs, next_obs, 0)``, each ``[..., state_dim]``; ``mask`` and ``generator`` are unused."""
        state = diff_drive_dynamics(obs[..., :3], action, **self.dynamics)
        next_obs = torch.cat([state, obs[..., 3:]], dim=-1)
        return next_obs, next_obs, torch.zeros_like(next_obs)


class PurePursuit(TensorDictModuleBase):
    """Steers one robot at its active waypoint (``target`` in the tensordict) with exploration noise.

    ``v = speed * max(cos e, 0)``, ``omega = turn_gain * e`` for the heading error ``e``, plus
    Gaussian noise of std ``noise`` on each; with probability ``random_prob`` a uniform random
    action instead. Clipped to the robot's bounds. It draws from its own seeded generator.

    The env's heading is continuous (never wrapped), and turning the short way to each waypoint
    would let it drift without bound (to +-12 rad over 4,000 steps): a model would then have to
    learn ``cos theta`` over many periods. So the desired heading is taken within ``pi`` of a
    centre ``c`` drawn uniformly in ``[-pi, pi)`` per controller, ``e = c + wrap(bearing - c) -
    theta``: the robot sometimes turns the long way round, and its heading stays in ``[c - pi,
    c + pi]``, so data from several seeds covers ``[-2 pi, 2 pi]``.

    Keyword Args:
        speed: the forward speed when facing the waypoint, m/s.
        turn_gain: rad/s of turn per rad of heading error.
        noise: std of the Gaussian noise on ``(v, omega)``.
        random_prob: probability of a uniform random action.
        seed: seed of the controller's generator (and of its heading centre).
        obs_key, target_key, action_key: TensorDict keys (one env: unbatched entries).

    Example:
        >>> env = make_mission_env(Mission([(1.0, 0.0)], max_steps=50))
        >>> controller = PurePursuit(speed=0.7, turn_gain=1.5, noise=[0.0, 0.0], random_prob=0.0, seed=0)
        >>> _ = env.set_seed(0)
        >>> bool(env.rollout(50, controller)["next", "success"][-1])
        True
    """

    def __init__(
        self,
        *,
        speed: float,
        turn_gain: float,
        noise: Sequence[float],
        random_prob: float,
        seed: int,
        obs_key: NestedKey = "observation",
        target_key: NestedKey = "target",
        action_key: NestedKey = "action",
    ) -> None:
        super().__init__()
        self.in_keys, self.out_keys = [obs_key, target_key], [action_key]
        self.speed, self.turn_gain, self.random_prob = float(speed), float(turn_gain), float(random_prob)
        self.noise = torch.as_tensor(list(noise), dtype=torch.float32)
        self.high = torch.tensor([V_MAX, OMEGA_MAX])
        self.generator = torch.Generator().manual_seed(seed)
        self.centre = float((torch.rand((), generator=self.generator) * 2 - 1) * math.pi)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        obs, target = td[self.in_keys[0]], td[self.in_keys[1]]
        bearing = torch.atan2(target[1] - obs[1], target[0] - obs[0])
        error = self.centre + wrap_angle(bearing - self.centre) - obs[2]
        action = torch.stack([self.speed * error.cos().clamp_min(0.0), self.turn_gain * error])
        action = action + self.noise * torch.randn(2, generator=self.generator)
        if float(torch.rand((), generator=self.generator)) < self.random_prob:
            action = (torch.rand(2, generator=self.generator) * 2 - 1) * self.high
        return td.set(self.out_keys[0], torch.maximum(torch.minimum(action, self.high), -self.high))
