"""A user's tasks whose worlds fail: the continuous cartpole behind a sensor that drops out at a
fixed step of every episode, and behind a motor driver that fails once."""
import gymnasium
import numpy as np
from torchrl.envs import GymWrapper

from torchrl_cady.envs import CARTPOLE_TASK, TaskSpec

#: The driver's fault, shared by every env of the process like a real device's: ``fail_in`` steps
#: from now, ``step`` raises once (``None``: never).
DRIVER = {"fail_in": None}


class SensorDropout(gymnasium.Wrapper):
    """Observation entry ``index`` reads NaN at step ``step`` of every episode (1: the first)."""

    def __init__(self, env, index: int, step: int) -> None:
        super().__init__(env)
        self.index, self.step_at, self.t = index, step, 0

    def reset(self, **kwargs):
        self.t = 0
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.t += 1
        if self.t == self.step_at:
            obs = np.array(obs, copy=True)
            obs[self.index] = np.nan
        return obs, reward, terminated, truncated, info


class FailingDriver(gymnasium.Wrapper):
    """``step`` raises once, when :data:`DRIVER`'s countdown reaches zero."""

    def step(self, action):
        if DRIVER["fail_in"] is not None:
            DRIVER["fail_in"] -= 1
            if DRIVER["fail_in"] <= 0:
                DRIVER["fail_in"] = None
                raise RuntimeError("motor driver: no response on the CAN bus")
        return self.env.step(action)


def _cartpole_task(name: str, wrap) -> TaskSpec:
    def make_base_env(device="cpu", **kwargs):
        return GymWrapper(wrap(gymnasium.make(CARTPOLE_TASK.env_id, **kwargs)), device=device)

    return TaskSpec(name=name, env_id=None, make_base_env=make_base_env, state_names=CARTPOLE_TASK.state_names,
                    action_names=CARTPOLE_TASK.action_names, reward_fn=CARTPOLE_TASK.reward_fn,
                    termination_fn=CARTPOLE_TASK.termination_fn, true_graph=CARTPOLE_TASK.true_graph)


def sensor_dropout_task(variable: str = "x_dot", step: int = 10) -> TaskSpec:
    """The cartpole whose ``variable`` reads NaN at step ``step`` of every episode."""
    index = CARTPOLE_TASK.state_names.index(variable)
    return _cartpole_task("dropout_cartpole", lambda env: SensorDropout(env, index, step))


def failing_driver_task() -> TaskSpec:
    """The cartpole whose ``step`` raises once, as :data:`DRIVER` says."""
    return _cartpole_task("driver_cartpole", FailingDriver)
