"""A user's task: the continuous cartpole with a reward of their own (stay near the centre)."""
import torch

from torchrl_cady.envs import CARTPOLE_TASK, TaskSpec
from torchrl_cady.envs.cartpole import cartpole_termination


def centred_reward(obs, action, next_obs):
    return 1.0 - next_obs[..., 0].abs().clamp(max=1.0)


def make_task(name: str = "centred_cartpole") -> TaskSpec:
    return TaskSpec(name=name, env_id=CARTPOLE_TASK.env_id, state_names=CARTPOLE_TASK.state_names,
                    action_names=CARTPOLE_TASK.action_names, reward_fn=centred_reward,
                    termination_fn=cartpole_termination, true_graph=CARTPOLE_TASK.true_graph)


def not_a_task():
    return torch.zeros(3)
