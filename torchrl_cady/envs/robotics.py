"""What the gymnasium-robotics tasks share: importing the package quietly and making its envs.

``import gymnasium_robotics`` registers its envs and prints a notice about its Adroit envs (which
no task here uses) to stderr; ``import_gymnasium_robotics`` swallows that print. The Fetch
envs also need ``torchrl_cady.envs._robotics_compat`` under our mujoco, applied here.
"""
from __future__ import annotations

import contextlib
import io

from torchrl.envs import GymEnv

from ._robotics_compat import patch_joint_accessors

__all__ = ["import_gymnasium_robotics", "make_robotics_env"]


def import_gymnasium_robotics():
    """Import gymnasium-robotics (registering its envs) without its import-time notice.

    Returns:
        the ``gymnasium_robotics`` module.

    Raises:
        ImportError: gymnasium-robotics is not installed.
    """
    with contextlib.redirect_stderr(io.StringIO()):
        import gymnasium_robotics
    patch_joint_accessors()  # Fetch under mujoco >= 3.12; a no-op where not needed
    return gymnasium_robotics


def make_robotics_env(env_id: str, *, device="cpu", **kwargs) -> GymEnv:
    """torchrl's ``GymEnv`` of a gymnasium-robotics id (a ``TaskSpec.make_base_env``).

    Args:
        env_id: the gymnasium id, e.g. ``"FetchReachDense-v4"``.

    Keyword Args:
        device: the env's device.
        **kwargs: further keywords of ``GymEnv`` (and of the gymnasium env).

    Returns:
        the :class:`~torchrl.envs.GymEnv`.
    """
    import_gymnasium_robotics()
    return GymEnv(env_id, device=device, **kwargs)
