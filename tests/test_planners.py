"""Exact-answer, contract and "it balances" tests for the CEM and MPPI planners."""
import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import Bounded, Unbounded
from torchrl.envs import GymEnv, SerialEnv, StepCounter, TransformedEnv
from torchrl.envs.utils import check_env_specs

import torchrl_cady.envs  # noqa: F401  (registers the gymnasium id)
from torchrl_cady.envs import get_task
from torchrl_cady.envs.cartpole import CARTPOLE_ENV_ID, cartpole_dynamics, cartpole_reward, cartpole_termination
from torchrl_cady.planners import CEMPlanner, MPCPlanner, MPPIPlanner
from torchrl_cady.world_models import TensorDictPredictor
from torchrl_cady.world_models import CADYWorldModel

PLANNERS = {
    "cem": (CEMPlanner, {}),
    # returns here are O(1), not O(horizon) as on the cartpole: a sharper softmax, a smaller noise
    "mppi": (MPPIPlanner, {"inverse_temperature": 10.0, "noise_std": 0.2, "population": 1000}),
}


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


class Integrator(nn.Module):
    """``next_obs = obs + action``: a world model with a known optimum for quadratic objectives."""

    def __init__(self, dim: int = 2) -> None:
        super().__init__()
        self.state_dim = self.action_dim = dim
        self.calls = []

    def predict(self, obs, action, mask=None):
        self.calls.append(tuple(obs.shape))
        nxt = obs + action
        return nxt, nxt, torch.zeros_like(nxt)


class TrueCartpole(nn.Module):
    """The env's own physics behind ``predict``: planning with a perfect model."""

    state_dim, action_dim = 4, 1

    def predict(self, obs, action, mask=None):
        nxt = cartpole_dynamics(obs, action)
        return nxt, nxt, torch.zeros_like(nxt)


def box(low, high):
    low, high = torch.tensor(low, dtype=torch.float32), torch.tensor(high, dtype=torch.float32)
    return Bounded(low, high, shape=low.shape)


def make(kind, model, reward, termination=None, spec=None, **kwargs):
    cls, defaults = PLANNERS[kind]
    return cls(model, reward, termination, spec if spec is not None else box([-1.0, -1.0], [1.0, 1.0]),
               **{"population": 300, "horizon": 3, "iterations": 8, **defaults, **kwargs})


def action_target(target):
    target = torch.as_tensor(target)
    return lambda obs, action, next_obs: -(action - target).pow(2).sum(-1)


# --- exact answers ------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", PLANNERS)
def test_finds_the_optimum_of_an_action_quadratic(kind):
    target = torch.tensor([0.3, -0.5])
    planner = make(kind, Integrator(), action_target(target))
    td = planner(TensorDict(observation=torch.zeros(2)))
    # every step of the optimised plan sits at the target; the shifted plan is in [-1, 1] units
    assert torch.allclose(td["action"], target, atol=0.05)
    assert torch.allclose(td["next", planner.plan_key][:-1], target.expand(2, 2), atol=0.05)
    assert torch.equal(td["next", planner.plan_key][-1], torch.zeros(2))


@pytest.mark.parametrize("kind", PLANNERS)
def test_finds_the_optimum_through_the_model(kind):
    # next_obs = obs + action and reward -||next_obs - goal||^2 every step: jump to the goal at
    # once (action = goal - obs), then stay (action 0).
    obs, goal = torch.tensor([0.2, -0.1]), torch.tensor([0.7, -0.6])
    reward = lambda o, a, n: -(n - goal).pow(2).sum(-1)  # noqa: E731
    planner = make(kind, Integrator(), reward)
    action, plan = planner.plan(obs)
    assert torch.allclose(action, goal - obs, atol=0.05)
    assert plan[:-1].abs().max() < 0.1


@pytest.mark.parametrize("kind", PLANNERS)
def test_actions_stay_in_bounds_when_the_optimum_is_outside(kind):
    spec = box([-1.0, 0.0], [0.5, 2.0])  # asymmetric bounds; the optimum (3, -3) is outside
    planner = make(kind, Integrator(), action_target([3.0, -3.0]), spec=spec, horizon=1, iterations=10)
    action, _ = planner.plan(torch.zeros(5, 2))
    assert (action >= spec.space.low).all() and (action <= spec.space.high).all()
    assert torch.allclose(action, torch.tensor([0.5, 0.0]).expand(5, 2), atol=0.05)
    # candidates too: every sequence the model sees is inside the box
    planner = make(kind, Integrator(), lambda o, a, n: torch.randn(a.shape[:-1]), spec=spec)
    recorded = []
    planner.reward_fn = lambda o, a, n: (recorded.append(a.clone()), torch.zeros(a.shape[:-1]))[1]
    planner.plan(torch.zeros(2))
    seen = torch.cat(recorded).reshape(-1, 2)
    assert (seen >= spec.space.low).all() and (seen <= spec.space.high).all()


@pytest.mark.parametrize("kind", PLANNERS)
def test_nan_returns_rank_last(kind):
    # The best finite return is at a = (0, 0); every candidate with a positive first coordinate
    # gets NaN. Scored as "almost zero" (mbrl-lib) they would win; scored as -inf they never do.
    def reward(o, a, n):
        r = -(a - 0.9).pow(2).sum(-1)
        return torch.where(a[..., 0] > 0, torch.full_like(r, math.nan), r)

    planner = make(kind, Integrator(), reward, horizon=1)
    action, _ = planner.plan(torch.zeros(2))
    assert -0.25 < action[0] <= 1e-6  # MPPI's fixed noise keeps its mean a little inside
    returns = planner.score(torch.zeros(2), torch.tensor([[[[0.5, 0.0]]], [[[-0.5, 0.0]]]]).reshape(2, 1, 2))
    assert returns[0] == -math.inf and torch.isfinite(returns[1])
    # every return NaN: still a finite action inside the box
    planner.reward_fn = lambda o, a, n: torch.full(a.shape[:-1], math.nan)
    action, plan = planner.plan(torch.zeros(2))
    assert torch.isfinite(action).all() and action.abs().max() <= 1 and torch.isfinite(plan).all()


def test_rewards_after_termination_count_zero():
    # 1-D integrator, reward 1 + next_obs, terminate once next_obs > 1.5: with steps of 1 the
    # trajectory 1, 2, 3, 4 terminates at step 2 (next_obs 2), which keeps its reward 1 + 2.
    planner = CEMPlanner(Integrator(1), lambda o, a, n: 1 + n[..., 0], lambda o, a, n: n[..., 0] > 1.5,
                         box([-1.0], [1.0]), population=2, elite_ratio=0.5, horizon=4, iterations=1)
    actions = torch.tensor([[1.0], [1.0], [1.0], [1.0]]).expand(2, 4, 1).clone()
    actions[1] = -1.0  # never terminates: 1 + (-1 - 2 - 3 - 4) = -6
    returns = planner.score(torch.zeros(1), actions)
    assert returns.tolist() == [2.0 + 3.0, -6.0]


def test_particles_are_independent_rollouts_scored_by_their_mean():
    class Noisy(Integrator):
        def predict(self, obs, action, mask=None):
            nxt = obs + action + torch.randn_like(obs)
            self.calls.append(tuple(obs.shape))
            return nxt, nxt, torch.ones_like(nxt)

    model = Noisy(1)
    planner = CEMPlanner(model, lambda o, a, n: n[..., 0], None, box([-1.0], [1.0]),
                         population=4, elite_ratio=0.25, horizon=2, iterations=3, particles=500)
    returns = planner.score(torch.zeros(1), torch.zeros(4, 2, 1))
    # each return averages 500 draws of x1 + x2 = 2 w1 + w2: mean 0, std sqrt(5 / 500) = 0.1
    assert returns.abs().max() < 0.5 and returns.std() > 0
    model.calls.clear()
    planner(TensorDict(observation=torch.zeros(3, 1), batch_size=[3]))
    # B x population x particles rolled out as one batch, one model call per imagined step
    assert model.calls == [(3 * 4 * 500, 1)] * (2 * 3)


def test_particle_reduction_max_scores_the_best_particle():
    # particle j of every candidate steps by j (rows are [candidate, particle], particles innermost):
    # over horizon 2, x2 = 2 (a + j); mean over 4 particles: 2a + 3, max: 2a + 6
    class ByParticle(Integrator):
        def predict(self, obs, action, mask=None):
            offset = (torch.arange(obs.shape[0]) % 4).to(obs.dtype).unsqueeze(-1)
            nxt = obs + action + offset
            return nxt, nxt, torch.zeros_like(nxt)

    actions = torch.tensor([0.5, -0.25]).reshape(2, 1, 1).expand(2, 2, 1).clone()
    scores = {}
    for reduction in ("mean", "max"):
        planner = CEMPlanner(ByParticle(1), lambda o, a, n: n[..., 0], None, box([-1.0], [1.0]), population=2,
                             horizon=2, iterations=1, particles=4, elite_ratio=0.5, particle_reduction=reduction)
        # rewards x1 + x2 = (a + j) + 2 (a + j) = 3 (a + j)
        scores[reduction] = planner.score(torch.zeros(1), actions).tolist()
    assert scores == {"mean": [3 * (0.5 + 1.5), 3 * (-0.25 + 1.5)], "max": [3 * (0.5 + 3), 3 * (-0.25 + 3)]}
    with pytest.raises(ValueError, match="particle_reduction must be one of"):
        CEMPlanner(ByParticle(1), lambda o, a, n: n[..., 0], None, box([-1.0], [1.0]), particle_reduction="median")


def test_exploration_bonus_is_the_particles_spread_on_the_chosen_entries():
    # Two state entries; particle j of 2 moves entry 0 by a * (1 + j) and entry 1 by j (rows are
    # [candidate, particle]). After steps 1, 2 the particles' entry-0 values are (a, 2a), (2a, 4a):
    # spread sqrt(var) = a / 2 and a; entry 1: 0, 1 and 0, 2, spread 1/2 and 1.
    class Apart(nn.Module):
        state_dim, action_dim = 2, 1

        def predict(self, obs, action, mask=None):
            j = (torch.arange(obs.shape[0]) % 2).to(obs.dtype)
            nxt = obs + torch.stack([action[:, 0] * (1 + j), j], -1)
            return nxt, nxt, torch.zeros_like(nxt)

    actions = torch.tensor([1.0, 0.5]).reshape(2, 1, 1).expand(2, 2, 1).clone()
    reward = lambda o, a, n: torch.zeros(n.shape[:-1])  # noqa: E731: the score is the bonus alone

    def score(**kwargs):
        planner = CEMPlanner(Apart(), reward, None, box([-1.0], [1.0]), population=2, horizon=2, iterations=1,
                             particles=2, elite_ratio=0.5, **kwargs)
        return planner.score(torch.zeros(2), actions).tolist()

    assert score() == [0.0, 0.0]  # no bonus by default
    assert score(exploration_weight=2.0, exploration_dims=[0]) == pytest.approx([2 * 1.5 * 1.0, 2 * 1.5 * 0.5])
    assert score(exploration_weight=1.0, exploration_dims=[1]) == pytest.approx([1.5, 1.5])
    both = [(a * a / 4 + 1 / 4) ** 0.5 + (a * a + 1) ** 0.5 for a in (1.0, 0.5)]  # sqrt of summed variances
    assert score(exploration_weight=1.0) == pytest.approx(both)


def test_exploration_bonus_stops_when_a_particle_terminates():
    class Apart(Integrator):  # particle 1 steps by 1, particle 0 stays; termination once x > 1.5
        def predict(self, obs, action, mask=None):
            nxt = obs + (torch.arange(obs.shape[0]) % 2).to(obs.dtype).unsqueeze(-1)
            return nxt, nxt, torch.zeros_like(nxt)

    planner = CEMPlanner(Apart(1), lambda o, a, n: torch.zeros(n.shape[:-1]), lambda o, a, n: n[..., 0] > 1.5,
                         box([-1.0], [1.0]), population=2, horizon=4, iterations=1, particles=2, elite_ratio=0.5,
                         exploration_weight=1.0)
    # particle 1 at 1, 2 (terminates at step 2: that step still counts), 3, 4: spreads 0.5 + 1.0
    assert planner.score(torch.zeros(1), torch.zeros(2, 4, 1)).tolist() == pytest.approx([1.5, 1.5])


@pytest.mark.parametrize("kwargs, match", [
    (dict(exploration_weight=1.0), "needs particles >= 2"),
    (dict(exploration_weight=-0.1, particles=2), "exploration_weight must be a finite number in"),
    (dict(exploration_weight=float("nan"), particles=2), "exploration_weight must be a finite number in"),
    (dict(exploration_weight=1.0, particles=2, exploration_dims=[1]), "index past the state's 1 entries"),
    (dict(exploration_weight=1.0, particles=2, exploration_dims=[0, 0]), "distinct state indices"),
    (dict(exploration_weight=1.0, particles=2, exploration_dims=[]), "distinct state indices"),
])
def test_exploration_bonus_refuses_bad_settings(kwargs, match):
    with pytest.raises(ValueError, match=match):
        CEMPlanner(Integrator(1), lambda o, a, n: n[..., 0], None, box([-1.0], [1.0]), **kwargs)


# --- warm start -----------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", PLANNERS)
def test_warm_start_is_the_shifted_plan_and_is_init_resets_it(kind):
    target = torch.tensor([0.3, -0.5])
    planner = make(kind, Integrator(), action_target(target))
    td = planner(TensorDict(observation=torch.zeros(2)))
    plan = td["next", planner.plan_key]
    # with the target's plan as warm start, one cheap iteration already lands on the target
    planner.iterations = 1
    torch.manual_seed(1)
    warm = planner(TensorDict({"observation": torch.zeros(2), planner.plan_key: plan}))["action"]
    torch.manual_seed(1)
    reset = planner(TensorDict({"observation": torch.zeros(2), planner.plan_key: plan,
                                "is_init": torch.ones(1, dtype=torch.bool)}))
    torch.manual_seed(1)
    cold = planner(TensorDict(observation=torch.zeros(2)))["action"]
    assert (warm - target).norm() < 0.5 * (cold - target).norm()
    assert torch.equal(reset["action"], cold)  # is_init True: same as no plan at all


def _stopped_cartpole(max_steps):
    return TransformedEnv(GymEnv(CARTPOLE_ENV_ID), StepCounter(max_steps=max_steps))


def _cem(env, **kwargs):
    settings = {"population": 30, "horizon": 6, "iterations": 2, **kwargs}
    return CEMPlanner(TrueCartpole(), cartpole_reward, cartpole_termination, env.action_spec, **settings)


def test_collector_resets_the_plan_at_every_episode_start():
    env = _stopped_cartpole(5)
    env.set_seed(0)
    planner = _cem(env)
    collector = Collector(env, planner, frames_per_batch=12, total_frames=12, auto_register_policy_transforms=True)
    data = next(iter(collector))
    collector.shutdown()
    plan, is_init = data[planner.plan_key], data["is_init"].squeeze(-1)
    assert is_init.tolist() == [True, False, False, False, False] * 2 + [True, False]
    assert (plan[is_init] == 0).all()
    assert (plan[~is_init].abs().amax((-1, -2)) > 0).all()
    # within an episode the plan read at t + 1 is the one written at t
    assert torch.equal(data["next", planner.plan_key][:4], plan[1:5])


def test_collector_with_several_envs_plans_them_in_one_call_and_resets_each():
    env = SerialEnv(2, [lambda: _stopped_cartpole(4), lambda: _stopped_cartpole(6)])
    env.set_seed(0)
    planner = _cem(env)
    calls = []
    planner.register_forward_hook(lambda module, args, out: calls.append(args[0].batch_size))
    collector = Collector(env, planner, frames_per_batch=16, total_frames=16, auto_register_policy_transforms=True)
    data = next(iter(collector))
    collector.shutdown()
    assert data.batch_size == (2, 8) and all(shape == (2,) for shape in calls)
    is_init = data["is_init"].squeeze(-1)
    assert is_init[0].tolist() == [True, False, False, False] * 2
    assert is_init[1].tolist() == [True] + [False] * 5 + [True, False]
    assert (data[planner.plan_key][is_init] == 0).all()
    assert (data[planner.plan_key][~is_init].abs().amax((-1, -2)) > 0).all()


def test_planner_times_its_own_calls():
    """``timings`` counts plan calls (one per action, all envs of the batch together) and their ms."""
    env = SerialEnv(2, [lambda: _stopped_cartpole(4), lambda: _stopped_cartpole(6)])
    env.set_seed(0)
    planner = _cem(env)
    assert planner.timings.calls == 0 and math.isnan(planner.timings.mean_ms)
    collector = Collector(env, planner, frames_per_batch=16, total_frames=16, auto_register_policy_transforms=True)
    next(iter(collector))
    collector.shutdown()
    timings = planner.timings
    calls = timings.calls
    assert calls in (8, 9) and 0 < timings.last_ms <= timings.total_ms  # 8 frames (+1 if the collector probes the policy)
    assert timings.mean_ms == pytest.approx(timings.total_ms / calls)
    planner.plan(torch.zeros(4))
    assert timings.calls == calls + 1
    timings.reset()
    assert (timings.calls, timings.total_ms) == (0, 0.0)


def test_primer_passes_env_checks():
    env = TransformedEnv(SerialEnv(2, lambda: GymEnv(CARTPOLE_ENV_ID)))
    planner = _cem(env)
    env.append_transform(planner.make_tensordict_primer())
    check_env_specs(env)
    assert env.reset()[planner.plan_key].shape == (2, 6, 1)


# --- it balances ---------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kind, settings",
    [
        ("cem", {"population": 100, "horizon": 15, "iterations": 3}),
        ("mppi", {"population": 100, "horizon": 15, "iterations": 3}),  # MPPI's defaults otherwise
    ],
)
def test_keeps_the_cartpole_up_with_the_true_dynamics(kind, settings):
    env = GymEnv(CARTPOLE_ENV_ID)  # 200-step limit
    env.set_seed(0)
    cls = {"cem": CEMPlanner, "mppi": MPPIPlanner}[kind]
    planner = cls(TrueCartpole(), cartpole_reward, cartpole_termination, env.action_spec, **settings)
    collector = Collector(env, planner, frames_per_batch=200, total_frames=200, auto_register_policy_transforms=True)
    data = next(iter(collector))
    collector.shutdown()
    first_episode = data["collector", "traj_ids"] == data["collector", "traj_ids"][0]
    assert data["next", "reward"][first_episode].sum() >= 190


def test_upright_objective_ranks_the_survivors_the_flat_reward_ties():
    # The env's reward is 1 per step alive: with a perfect model nearly every candidate scores the
    # full horizon, and the plan is the mean of arbitrary survivors. The upright objective ranks them.
    task = get_task("cartpole")
    spec = Bounded(-1.0, 1.0, shape=(1,))
    lean, tied = {}, {}
    for name in ("reward", "upright"):
        torch.manual_seed(0)
        planner = CEMPlanner(TrueCartpole(), task.objective(name), task.termination_fn, spec,
                             population=100, horizon=15, iterations=3)
        obs, plan, thetas = torch.tensor([0.0, 0.0, 0.05, 0.0]), None, []
        for _ in range(100):
            action, plan = planner.plan(obs, plan)
            obs = cartpole_dynamics(obs, action)
            thetas.append(obs[2].abs().item())
        assert not cartpole_termination(None, None, obs)
        lean[name], tied[name] = sum(thetas[50:]) / 50, planner.ties.fraction
        assert planner.ties.count == 100 * 3  # one per refit
    assert lean["upright"] < lean["reward"] / 3, lean
    assert tied["reward"] > 0.9 and tied["upright"] < 0.05, tied


def test_plans_with_the_cady_model_and_batches():
    model = CADYWorldModel.from_preset("cartpole", 4, 1)
    env = GymEnv(CARTPOLE_ENV_ID)
    planner = CEMPlanner(model, cartpole_reward, cartpole_termination, env.action_spec,
                         population=20, horizon=4, iterations=2, particles=2)
    td = planner(TensorDict(observation=torch.zeros(3, 2, 4), batch_size=[3, 2]))
    assert td["action"].shape == (3, 2, 1) and td["next", "cem_plan"].shape == (3, 2, 4, 1)
    assert (td["action"].abs() <= 1).all()


@pytest.mark.parametrize("kind", PLANNERS)
def test_batched_envs_are_planned_together(kind):
    # B envs with different start states: each jumps to the goal 0 (clamped into the box).
    obs = torch.tensor([[0.5, -0.5], [-0.2, 0.1], [2.0, 0.0]])
    model = Integrator()
    planner = make(kind, model, lambda o, a, n: -n.pow(2).sum(-1), horizon=1)
    td = planner(TensorDict(observation=obs, batch_size=[3]))
    assert td["action"].shape == (3, 2) and td["next", planner.plan_key].shape == (3, 1, 2)
    assert torch.allclose(td["action"], (-obs).clamp(-1, 1), atol=0.05)
    assert model.calls == [(3 * planner.population, 2)] * 8  # one model call per step and iteration


def test_tensordict_world_model_goes_through_the_adapter():
    step = TensorDictModule(lambda o, a: o + a, in_keys=["observation", "action"], out_keys=[("next", "observation")])
    reward = action_target([0.3, -0.5])
    planner = make("cem", step, reward)
    assert isinstance(planner.predictor, TensorDictPredictor)
    torch.manual_seed(3)
    via_adapter = planner.plan(torch.zeros(2))[0]
    torch.manual_seed(3)
    direct = make("cem", Integrator(), reward).plan(torch.zeros(2))[0]
    assert torch.equal(via_adapter, direct)


def test_plans_on_the_device_of_its_model():
    model = Integrator()
    model.register_buffer("anchor", torch.zeros(1, device="meta"))  # a model living elsewhere
    planner = make("cem", model, action_target([0.3, -0.5]))
    assert {buffer.device.type for buffer in planner.buffers()} == {"meta"}
    assert make("cem", Integrator(), action_target([0.3, -0.5])).to("meta").action_low.device.type == "meta"


# --- bad input ------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        ({"elite_ratio": 0.001, "population": 100}, ValueError, "elite count"),
        ({"population": 1}, ValueError, "population"),
        ({"horizon": 0}, ValueError, "horizon"),
        ({"iterations": 0}, ValueError, "iterations"),
        ({"particles": 0}, ValueError, "particles"),
        ({"alpha": 1.0}, ValueError, "alpha"),
    ],
)
def test_cem_rejects_bad_hyperparameters(kwargs, error, match):
    with pytest.raises(error, match=match):
        CEMPlanner(Integrator(), action_target([0.0, 0.0]), None, box([-1.0, -1.0], [1.0, 1.0]), **kwargs)


@pytest.mark.parametrize(
    "kwargs, match",
    [({"population": 1}, "population"), ({"horizon": 0}, "horizon"), ({"noise_std": 0.0}, "noise_std"),
     ({"inverse_temperature": -1.0}, "inverse_temperature"), ({"noise_correlation": 1.0}, "noise_correlation")],
)
def test_mppi_rejects_bad_hyperparameters(kwargs, match):
    with pytest.raises(ValueError, match=match):
        MPPIPlanner(Integrator(), action_target([0.0, 0.0]), None, box([-1.0, -1.0], [1.0, 1.0]), **kwargs)


def test_rejects_bad_specs_models_and_inputs():
    reward = action_target([0.0, 0.0])
    with pytest.raises(ValueError, match="action dimension"):
        CEMPlanner(Integrator(2), reward, None, box([-1.0], [1.0]))
    with pytest.raises(TypeError, match="action_spec is required"):
        CEMPlanner(Integrator(), reward)
    with pytest.raises(ValueError, match="bounded action spec"):
        CEMPlanner(Integrator(), reward, None, Unbounded(shape=(2,)))
    with pytest.raises(TypeError, match="predict"):
        CEMPlanner(nn.Linear(2, 2), reward, None, box([-1.0, -1.0], [1.0, 1.0]))
    with pytest.raises(TypeError, match="reward_fn"):
        CEMPlanner(Integrator(), None, None, box([-1.0, -1.0], [1.0, 1.0]))
    planner = make("cem", Integrator(), reward)
    with pytest.raises(KeyError, match="observation"):
        planner(TensorDict(obs=torch.zeros(2)))
    with pytest.raises(ValueError, match="end in dimension 2"):
        planner(TensorDict(observation=torch.zeros(3)))
    with pytest.raises(ValueError, match="cem_plan"):
        planner(TensorDict(observation=torch.zeros(2), cem_plan=torch.zeros(5, 2)))
    planner.reward_fn = lambda o, a, n: torch.zeros(7)
    with pytest.raises(ValueError, match="reward_fn must return one value per transition"):
        planner.plan(torch.zeros(2))


def test_base_class_is_abstract():
    assert issubclass(CEMPlanner, MPCPlanner) and issubclass(MPPIPlanner, MPCPlanner)
    with pytest.raises(TypeError):
        MPCPlanner(Integrator(), action_target([0.0, 0.0]), None, box([-1.0, -1.0], [1.0, 1.0]),
                   horizon=2, population=4, iterations=1)


def test_fused_rollout_scores_like_predict():
    """CADY's rollout steps through its fused rollout_step; a loop over predict with the same masks
    gives the same imagined states, so the planner scores the same returns."""
    torch.manual_seed(0)
    model = CADYWorldModel.from_preset("cartpole", ["x", "x_dot", "theta", "theta_dot"], ["force"],
                                       mask_mode="sample").eval()
    obs = torch.randn(256, 4) * torch.tensor([0.5, 0.5, 0.1, 0.5])
    model.fit_normalizers(obs, torch.rand(256, 1) * 2 - 1, obs + 0.02 * torch.randn(256, 4))
    assert model.rollout_step("mean") is not None
    start, actions = torch.randn(64, 4) * 0.05, torch.rand(10, 64, 1) * 2 - 1
    with torch.no_grad():
        torch.manual_seed(1)
        fused = model.rollout(start, actions, propagation="mean")
        torch.manual_seed(1)
        masks = model.structure.sample((10, 64), dtype=torch.float32, layout="rows")  # what rollout draws first
        plain = [start]
        for t in range(10):
            plain.append(model.predict(plain[-1], actions[t], masks[t])[1])
    assert fused[1:].std(1).min() > 0  # the candidates differ, so the comparison is not vacuous
    torch.testing.assert_close(fused, torch.stack(plain), rtol=1e-5, atol=1e-5)
    # sampled: the same masks, then the horizon's standard-normal noise [H, n, R] in one call
    with torch.no_grad():
        torch.manual_seed(2)
        fused = model.rollout(start, actions, propagation="sample")
        torch.manual_seed(2)
        masks = model.structure.sample((10, 64), dtype=torch.float32, layout="rows")
        noise = torch.randn(10, 4, 64)
        plain = [start]
        for t in range(10):
            _, loc, scale = model.predict(plain[-1], actions[t], masks[t])
            plain.append(loc + scale * noise[t].T)
    torch.testing.assert_close(fused, torch.stack(plain), rtol=1e-5, atol=1e-5)

    # the planner's score is the objective summed over the model's own rollout, nothing more
    planner = CEMPlanner(model, lambda o, a, n: -n.square().sum(-1), None, Bounded(-1.0, 1.0, shape=(1,)),
                         population=64, horizon=10, iterations=1, propagation="mean")
    torch.manual_seed(1)
    returns = planner.score(start[0], actions.permute(1, 0, 2))
    torch.manual_seed(1)
    with torch.no_grad():
        states = model.rollout(start[:1].expand(64, 4), actions, propagation="mean")
    torch.testing.assert_close(returns, -states[1:].square().sum(-1).sum(0))


def test_a_non_finite_observation_is_refused_naming_its_entries():
    """The planner refuses NaN / inf in the observation, naming each entry by batch index and variable."""
    env = GymEnv(CARTPOLE_ENV_ID)
    model = CADYWorldModel.from_preset("cartpole", ["x", "x_dot", "theta", "theta_dot"], ["force"])
    planner = CEMPlanner(model, cartpole_reward, None, env.action_spec, population=10, horizon=2, iterations=1)
    obs = torch.zeros(3, 4)
    obs[1, 2], obs[2, 0], obs[2, 3] = math.nan, math.inf, -math.inf
    with pytest.raises(ValueError, match=r"^observation contains 3 NaN or inf value\(s\): \[1\]: theta=nan; "
                                         r"\[2\]: x=inf, theta_dot=-inf\. The planner plans from finite"):
        planner.plan(obs)
    with pytest.raises(ValueError, match=r"contains 1 NaN or inf value\(s\): x_dot=nan\."):  # one env: no index
        planner(TensorDict({"observation": torch.tensor([0.0, math.nan, 0.0, 0.0])}, batch_size=[]))
    unnamed = CEMPlanner(Integrator(4), lambda o, a, n: -n.pow(2).sum(-1), None, Bounded(-1.0, 1.0, shape=(4,)),
                         population=10, horizon=2, iterations=1)
    with pytest.raises(ValueError, match=r"\[0, 1\]: entry 3=nan"):  # a model without names: the entry's index
        unnamed.plan(torch.tensor([[[0.0] * 4, [0.0, 0.0, 0.0, math.nan]]]))
