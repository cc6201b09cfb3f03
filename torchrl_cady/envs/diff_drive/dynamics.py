"""The wheeled robot's kinematics: a unicycle integrated with explicit Euler, batched in torch.

The state is ``[x, y, theta]``, the command ``[v, omega]`` with ``v in [-1, 1]`` m/s and
``omega in [-pi/3, pi/3]`` rad/s (the paper's Jackal; its Gazebo simulator is replaced by this
kinematic stand-in), and ``dt = 0.1`` s:

    x' = x + dt v cos(theta),   y' = y + dt v sin(theta),   theta' = theta + dt omega.

Two default-off effects make the dynamics harder to learn:

- *wheel slip*: ``v_eff = (1 - slip_v) v`` and ``omega_eff = (1 - slip_omega) omega`` (``slip``
  is one fraction for both or a pair); it changes no edge of the graph;
- *uneven terrain*: ``v_eff *= terrain_speed_factor(x, y, terrain)``, slow patches with
  wavelength ``L``; it makes ``x`` and ``y`` parents of ``dx`` and ``dy``
  (``diff_drive_true_graph(terrain=True)``).

The heading is not wrapped in the state (``wrap_theta=False``), because a wrapped heading jumps by
``2 pi`` and gives the delta ``d theta`` outliers a Gaussian delta model cannot fit;
:func:`wrap_angle` maps it to ``[-pi, pi)`` where a controller or a plot wants it.
"""
from __future__ import annotations

import math

import torch

__all__ = [
    "DIFF_DRIVE_ACTION_NAMES", "DIFF_DRIVE_DT", "DIFF_DRIVE_STATE_NAMES", "OMEGA_MAX", "TERRAIN_WAVELENGTH", "V_MAX",
    "diff_drive_dynamics", "diff_drive_true_graph", "terrain_speed_factor", "wrap_angle",
]

DIFF_DRIVE_DT = 0.1
V_MAX = 1.0
OMEGA_MAX = math.pi / 3
TERRAIN_WAVELENGTH = 4.0

DIFF_DRIVE_STATE_NAMES = ("x", "y", "theta")
DIFF_DRIVE_ACTION_NAMES = ("v", "omega")


def wrap_angle(angle):
    """Map angles (float, numpy or torch) to ``[-pi, pi)``.

    Args:
        angle: a float, a numpy array or a tensor.

    Returns:
        the wrapped angle, of the same type.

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

    Returns:
        the factor, of the shape of ``x`` and ``y`` broadcast.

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


def diff_drive_true_graph(*, terrain: bool = False) -> torch.Tensor:
    """Ground-truth parents of the state deltas, a bool mask ``[5, 3]`` indexed ``[input, output]``.

    Rows are the inputs ``x, y, theta, v, omega``; columns the deltas of ``x, y, theta``:
    ``dx <- theta, v``; ``dy <- theta, v``; ``d theta <- omega`` (5 of 15 edges). With uneven
    terrain the speed depends on the position, adding ``x, y -> dx, dy`` (9 edges). Slip scales
    the commands and changes no edge. With ``wrap_theta=True`` the ``d theta`` graph holds only
    away from the wrap.

    Args:
        terrain: the graph of the env with terrain on.

    Returns:
        a bool tensor ``[5, 3]`` indexed ``[input, output]``.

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
