"""The wheeled robot's recipe tools: the data-collecting controller and the mission plot.

Used by the robustness recipe (``recipes/robustness.py``, ``recipes/utils_robustness.py``); the
robot itself (kinematics, missions, env, task) is the library's, :mod:`torchrl_cady.envs.diff_drive`.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from torchrl_cady.envs.diff_drive import OMEGA_MAX, V_MAX, Mission, mission_figure, wrap_angle
from torchrl_cady.envs.diff_drive.missions import resolve_mission

__all__ = ["PurePursuit", "plot_mission"]


def plot_mission(trajectory_xy, mission: str | Mission, path: str | Path, *, title: str | None = None) -> Path:
    """Write a top-down PNG of a mission (start, numbered waypoints, reach circles) and a path.

    Uses matplotlib's Agg canvas directly, so it never touches pyplot or the global backend.

    Args:
        trajectory_xy: positions ``[T, 2]`` (or ``[T, 3]`` states; the first two columns are used),
            numpy, torch or nested lists.
        mission: a name in :data:`~torchrl_cady.envs.diff_drive.MISSIONS` or a :class:`Mission`.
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
    mission_figure(trajectory, resolve_mission(mission), title=title).savefig(path, format="png")
    return path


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
        >>> from torchrl_cady.envs.diff_drive import make_mission_env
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
