"""Compatibility of gymnasium-robotics 1.4.2 with mujoco >= 3.12 (our pin: 4.0.1), for the Fetch tasks.

What breaks: ``gymnasium_robotics.utils.mujoco_utils`` has four joint accessors
(``get_joint_qpos``, ``get_joint_qvel``, ``set_joint_qpos``, ``set_joint_qvel``) that end in
``assert joint_type in (mjJNT_HINGE, mjJNT_SLIDE)``, where ``joint_type`` is the ``numpy.int32``
of ``model.jnt_type``. From mujoco 3.12 on, ``mjtJoint`` members no longer compare equal to a
numpy integer inside ``in`` (``np.int32(3) == mjJNT_HINGE`` is True, ``np.int32(3) in
(mjJNT_HINGE,)`` is False), so every hinge or slide joint fails the assertion and every Fetch env
fails in its constructor. Measured: Fetch{Reach,Push}Dense-v4 build and step under mujoco 3.3.7,
3.8.0 and 3.11.0, and fail under 3.12.0, 3.13.0, 3.14.0, 3.17.0 and 4.0.1. Pusher-v5 works under
all of them (its trajectories differ by 1e-12 between 3.11.0 and 4.0.1), but pinning 3.11.0 would
move the whole project off the mujoco its Pusher results were measured with.

The fix, applied by :func:`patch_joint_accessors` only when the installed mujoco shows the
behaviour: the four functions are replaced, in that module, by versions that use mujoco's own
named access (``data.joint(name).qpos`` / ``.qvel``), which gives the same slice for every joint
type and raises ``KeyError`` for an unknown name (the originals assert). Nothing else of
gymnasium-robotics is changed, and no copy of it is kept here. ``tests/test_fetch.py`` checks the
replacements against ``jnt_qposadr`` / ``jnt_dofadr`` slicing on every joint of the Fetch models.
Remove this module once gymnasium-robotics compares joint types as integers.
"""
from __future__ import annotations

import numpy as np

__all__ = ["joint_type_check_is_broken", "patch_joint_accessors"]


def joint_type_check_is_broken() -> bool:
    """Whether ``numpy.int32 in (mjtJoint, ...)`` is False under the installed mujoco (>= 3.12)."""
    import mujoco

    hinge = mujoco.mjtJoint.mjJNT_HINGE
    return np.int32(int(hinge)) not in (hinge,)


def _get_joint_qpos(model, data, name):
    return data.joint(name).qpos.copy()


def _get_joint_qvel(model, data, name):
    return data.joint(name).qvel.copy()


def _set_joint_qpos(model, data, name, value):
    data.joint(name).qpos[:] = value


def _set_joint_qvel(model, data, name, value):
    data.joint(name).qvel[:] = value


_REPLACEMENTS = {
    "get_joint_qpos": _get_joint_qpos,
    "get_joint_qvel": _get_joint_qvel,
    "set_joint_qpos": _set_joint_qpos,
    "set_joint_qvel": _set_joint_qvel,
}


def patch_joint_accessors() -> bool:
    """Replace gymnasium-robotics' four joint accessors when the installed mujoco needs it.

    Idempotent. Returns whether the accessors are (now) the replacements.
    """
    if not joint_type_check_is_broken():
        return False
    from gymnasium_robotics.utils import mujoco_utils

    for name, function in _REPLACEMENTS.items():
        setattr(mujoco_utils, name, function)
    return True
