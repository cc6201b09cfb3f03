"""Faults of the world in the recipe loop: a sensor that drops out, a simulation that goes unstable.

A transition whose next observation or reward is not finite, or whose MuJoCo step went unstable
(MuJoCo's "Nan, Inf or huge value" check, after which it resets the simulation itself), is a
fault of the world, not data. The loop's answer, said once:

- every env the loop steps ends with :class:`TruncateOnWorldFault` (:func:`make_env`): such a
  step is flagged under ``world_fault`` and marked truncated and done, so the collector or the
  batched evaluation env resets there, and no policy ever sees its observation;
- :func:`cut_faults` takes the flagged transitions out of a collected batch (none enters the
  replay buffer), marks the last finite transition before each truncated, and says what it cut
  (:class:`Faults`: ``data/nonfinite_transitions`` in the trial's metrics, and one warning per
  trial naming the variables and the steps, :func:`warn_faults`);
- a run folder whose saved buffer holds non-finite transitions resumes without them
  (:func:`finite_saved_transitions`, with a warning saying how many);
- an error raised while a run goes on (an env whose ``step`` raises: a driver error) ends the run
  with a note naming its last finished trial, intact in the checkpoint, and ``resume=true``
  (:func:`noting_interruption`).

docs/reliability.md, "Faults from the world", has the user's side: how an env makes its own
faults visible.
"""
from __future__ import annotations

import contextlib
import warnings
from dataclasses import dataclass, field

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical
from torchrl.envs import EnvBase, Transform, TransformedEnv

from torchrl_cady.envs import TaskSpec

__all__ = ["FAULT_KEY", "UNSTABLE", "WorldFaultWarning", "TruncateOnWorldFault", "make_env", "Faults", "cut_faults",
           "without_flags", "warn_faults", "finite_saved_transitions", "noting_interruption"]

#: The flag :class:`TruncateOnWorldFault` writes at every step (and reset): this step is a fault.
FAULT_KEY = "world_fault"
#: The name given to a MuJoCo step that went unstable (its observation is finite: MuJoCo reset itself).
UNSTABLE = "MuJoCo instability"
_MUJOCO_BAD = ("mjWARN_BADQPOS", "mjWARN_BADQVEL", "mjWARN_BADQACC")  # "Nan, Inf or huge value in QPOS/QVEL/QACC"


class WorldFaultWarning(RuntimeWarning):
    """Transitions were cut for a fault of the world, or dropped from a saved buffer."""


class TruncateOnWorldFault(Transform):
    """Ends an episode at a step whose next ``observation`` or ``reward`` is not finite, or whose
    MuJoCo simulation went unstable: writes ``world_fault`` (bool ``[..., 1]``, ``False`` at reset)
    and sets ``truncated`` (where the env has it) and ``done`` there.

    MuJoCo instability is read from the simulation's own warning counters
    (``data.warning[mjWARN_BADQPOS | BADQVEL | BADQACC].number``, zeroed at each reset), found
    through a gymnasium env's ``unwrapped.data``; envs of other kinds are checked for finiteness only.

    Example:
        >>> from torchrl_cady.envs import get_task
        >>> env = make_env(get_task("cartpole"), seed=0)
        >>> env.rollout(3)["next", FAULT_KEY].any().item()
        False
    """

    def __init__(self, observation_key="observation", reward_key="reward") -> None:
        super().__init__(in_keys=[], out_keys=[FAULT_KEY])
        self.observation_key, self.reward_key = observation_key, reward_key
        self._mujoco: tuple | None = None  # (MjData, its bad-value warning indices), found at the first reset
        self._unstable = 0  # MuJoCo's bad-value warning count after the last step

    def _mujoco_data(self):
        if self._mujoco is None:
            gym_env = getattr(getattr(self.parent, "base_env", None), "_env", None)
            data = getattr(getattr(gym_env, "unwrapped", None), "data", None)
            if type(data).__name__ == "MjData":
                import mujoco

                self._mujoco = (data, [int(getattr(mujoco.mjtWarning, name)) for name in _MUJOCO_BAD])
            else:
                self._mujoco = (None, [])
        return self._mujoco

    def _unstable_count(self) -> int:
        data, kinds = self._mujoco_data()
        return 0 if data is None else sum(int(data.warning[k].number) for k in kinds)

    def _flag_shape(self, tensordict: TensorDictBase) -> torch.Size:
        return tensordict.get("done").shape if "done" in tensordict.keys() else (*tensordict.batch_size, 1)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self._unstable = self._unstable_count()
        tensordict_reset.set(FAULT_KEY, torch.zeros(self._flag_shape(tensordict_reset), dtype=torch.bool,
                                                     device=tensordict_reset.device))
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        shape = self._flag_shape(next_tensordict)
        fault = torch.zeros(shape, dtype=torch.bool, device=next_tensordict.device)
        for key in (self.observation_key, self.reward_key):
            value = next_tensordict.get(key)
            fault |= ~torch.isfinite(value.reshape(*shape[:-1], -1)).all(-1, keepdim=True)
        unstable = self._unstable_count()
        if unstable > self._unstable:  # MuJoCo reset the simulation within this step
            fault.fill_(True)
        self._unstable = unstable
        next_tensordict.set(FAULT_KEY, fault)
        for key in ("truncated", "done"):
            if key in next_tensordict.keys():
                next_tensordict.set(key, next_tensordict.get(key) | fault)
        return next_tensordict

    def transform_observation_spec(self, observation_spec):
        observation_spec[FAULT_KEY] = Categorical(2, shape=(*observation_spec.shape, 1), dtype=torch.bool,
                                                  device=observation_spec.device)
        return observation_spec


def make_env(task: TaskSpec, **kwargs) -> EnvBase:
    """``task.make_env(**kwargs)`` with :class:`TruncateOnWorldFault` last: the env the loop steps."""
    env = task.make_env(**kwargs)
    if isinstance(env, TransformedEnv):
        return env.append_transform(TruncateOnWorldFault())
    return TransformedEnv(env, TruncateOnWorldFault())


def without_flags(data: TensorDictBase) -> TensorDictBase:
    """``data`` without the ``world_fault`` entries (the replay buffer's transitions never hold them)."""
    return data.exclude(FAULT_KEY, ("next", FAULT_KEY))


@dataclass
class Faults:
    """What :func:`cut_faults` cut: for each cut transition, its step in its episode (1: the
    episode's first) and the variables that were not finite (or :data:`UNSTABLE`)."""

    steps: list[int] = field(default_factory=list)
    variables: list[tuple[str, ...]] = field(default_factory=list)

    @property
    def count(self) -> int:
        return len(self.steps)

    def describe(self, most: int = 10) -> str:
        """``"non-finite x_dot at steps 20, 20"``: the steps grouped by the variables at fault."""
        groups: dict[tuple[str, ...], list[int]] = {}
        for step, names in zip(self.steps, self.variables):
            groups.setdefault(names, []).append(step)
        parts = []
        for names, steps in groups.items():
            shown = ", ".join(map(str, steps[:most])) + (f" and {len(steps) - most} more" if len(steps) > most else "")
            what = UNSTABLE if names == (UNSTABLE,) else f"non-finite {', '.join(names)}"
            parts.append(f"{what} at step{'s' if len(steps) > 1 else ''} {shown}")
        return "; ".join(parts)


def cut_faults(data: TensorDictBase, task: TaskSpec) -> tuple[TensorDictBase, Faults]:
    """``(data, faults)``: a collected batch (one env's steps in time order, from an env of
    :func:`make_env`) without its flagged transitions and flags, the transition before each
    cut one marked truncated and done when it is of the same episode; and what was cut."""
    data = data.reshape(-1)
    # a reset's non-finite observation reaches only the step after it, which is cut too
    fault = data["next", FAULT_KEY].reshape(-1) | ~torch.isfinite(data["observation"]).all(-1)
    if not fault.any():
        return without_flags(data), Faults()
    done = data["next", "done"].reshape(-1)
    names = task.all_observation_names
    faults, start = Faults(), 0
    for i in range(fault.numel()):
        if fault[i]:
            faults.steps.append(i - start + 1)
            faults.variables.append(_culprits(data[i], names))
            if i > start and not fault[i - 1]:  # the episode's last finite transition
                for key in ("truncated", "done"):
                    if ("next", key) in data.keys(include_nested=True):
                        data["next", key][i - 1] = True
        if done[i]:
            start = i + 1
    return without_flags(data[~fault]), faults


def _culprits(step: TensorDictBase, names) -> tuple[str, ...]:
    """The variables of one flagged transition that are not finite, or :data:`UNSTABLE`."""
    out = []
    for prefix, obs in (("", step["next", "observation"]), ("observation ", step["observation"])):
        for j in (~torch.isfinite(obs.reshape(-1))).nonzero().flatten().tolist():
            name = names[j] if j < len(names) else str(j)
            if prefix + name not in out:
                out.append(prefix + name)
    if not torch.isfinite(step["next", "reward"]).all():
        out.append("reward")
    return tuple(out) or (UNSTABLE,)


def warn_faults(faults: Faults, trial: int, where: str = "collected") -> None:
    """One :class:`WorldFaultWarning` for the trial's cut transitions (nothing when there were none)."""
    if faults.count:
        warnings.warn(
            f"trial {trial}: {faults.count} {where} transition(s) cut for a fault of the world ({faults.describe()}): "
            "each episode ended there (truncated, env reset) and none of them entered the replay buffer",
            WorldFaultWarning, stacklevel=2)


def finite_saved_transitions(state: dict, run_dir) -> dict:
    """A saved replay buffer (``run_folder.transitions_state``) without its transitions that hold
    NaN or inf (a run folder written before the loop cut them), with a warning saying how many."""
    if not state["size"]:
        return state
    data = TensorDict(state["data"], batch_size=[state["size"]])
    finite = torch.ones(state["size"], dtype=torch.bool)
    for key in ("observation", "action", ("next", "observation"), ("next", "reward")):
        if key in data.keys(include_nested=True):
            finite &= torch.isfinite(data[key].reshape(state["size"], -1)).all(-1)
    if finite.all():
        return state
    dropped = int((~finite).sum())
    warnings.warn(f"{run_dir}: the saved replay buffer holds {dropped} of {state['size']} transitions with NaN or inf "
                  f"values; they were dropped, and the run resumes on the other {state['size'] - dropped}",
                  WorldFaultWarning, stacklevel=2)
    kept = data[finite]
    return {"size": kept.numel(), "data": kept.to_dict()}


@contextlib.contextmanager
def noting_interruption(folder):
    """Within the block (a run in ``folder``, a ``run_folder.RunFolder``), an error that stops the
    run (an env whose ``step`` raises, say) gets a note: the last finished trial, intact in the
    checkpoint, and ``resume=true``. Errors about the folder itself pass unchanged."""
    from run_folder import CHECKPOINT, CheckpointError, RunFolderError

    try:
        yield
    except (RunFolderError, CheckpointError):
        raise
    except Exception as error:
        try:
            trial = folder.load_latest().get("trial") if (folder.path / CHECKPOINT).exists() else None
        except CheckpointError as unreadable:
            error.add_note(f"the run in {folder.path} stopped, and its checkpoint cannot be read: {unreadable}")
            raise error
        if trial is not None:
            error.add_note(f"the run in {folder.path} stopped after its trial {trial}, which its checkpoint holds intact: "
                           f"resume=true redoes the interrupted trial {trial + 1} and goes on")
        else:
            error.add_note(f"the run in {folder.path} stopped before its first trial finished: nothing was saved, "
                           "run it again")
        raise
