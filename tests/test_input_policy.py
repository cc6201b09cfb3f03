"""The NaN/inf and dtype policy at the public boundaries (torchrl_cady.world_models.common), the
model settings saved with the weights, and the unfitted-model warning. Property-based tests run
derandomised (the same examples on every run)."""
import io
import math
import warnings

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from torchrl.data import Bounded

from torchrl_cady import CADYWorldModel, CausalStructure, PETSWorldModel, estimate_causal_structure, fit_world_model
from torchrl_cady.causal import integrated_gradients
from torchrl_cady.planners import CEMPlanner, MPPIPlanner
from torchrl_cady.world_models import PartialStateModel, UnfittedModelWarning
from torchrl_cady.world_models.common import Normalizer

SETTINGS = settings(derandomize=True, database=None, deadline=None, max_examples=30)
DTYPES = st.sampled_from([torch.float16, torch.bfloat16, torch.float32, torch.float64, torch.int32, torch.int64])
BAD = st.sampled_from([math.nan, math.inf, -math.inf])
NAMES = dict(state_names=["x", "v"], action_names=["u"])


def fitted(model, n=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs, act = torch.randn(n, 2, generator=g), torch.randn(n, 1, generator=g)
    model.fit_normalizers(obs, act, obs + 0.1 * act)
    return model


def models():
    return {
        "cady": fitted(CADYWorldModel(**NAMES)),
        "pets": fitted(PETSWorldModel(2, 1, ensemble_size=2, hidden_sizes=(8,))),
        "partial": PartialStateModel(fitted(CADYWorldModel(**NAMES)), 3, [0, 1]),
    }


MODELS = models()
MODELS_FULL = fitted(CADYWorldModel(**NAMES, structure=CausalStructure.full(**NAMES)))  # an f^C


def spec():
    return Bounded(-1.0, 1.0, shape=(1,))


def reward(obs, action, next_obs):
    return -next_obs[..., 0].abs()


# --- predict -----------------------------------------------------------------------------------
@SETTINGS
@given(kind=st.sampled_from(sorted(MODELS)), batch=st.lists(st.integers(0, 3), max_size=3), dtype=DTYPES)
def test_predict_takes_any_real_dtype_and_batch_shape(kind, batch, dtype):
    model = MODELS[kind]
    n = model.state_dim
    obs = torch.arange(math.prod(batch) * n).reshape(*batch, n).remainder(3).to(dtype)
    action = torch.ones(*batch, 1, dtype=dtype)
    torch.manual_seed(0)
    sample, loc, scale = model.predict(obs, action)
    for out in (sample, loc, scale):
        assert out.shape == (*batch, n) and out.dtype == torch.float32 and bool(torch.isfinite(out).all())
    torch.manual_seed(0)  # the same masks (CADY) and members (PETS) for the float32 call
    assert torch.equal(loc, model.predict(obs.float(), action.float())[1])


@SETTINGS
@given(kind=st.sampled_from(sorted(MODELS)), rows=st.integers(1, 5), which=st.sampled_from(["observation", "action"]),
       where=st.data(), bad=BAD, dtype=st.sampled_from([torch.float32, torch.float64]))
def test_predict_refuses_nan_and_inf_naming_the_tensor(kind, rows, which, where, bad, dtype):
    model = MODELS[kind]
    obs, action = torch.zeros(rows, model.state_dim, dtype=dtype), torch.zeros(rows, 1, dtype=dtype)
    target = obs if which == "observation" else action
    target.view(-1)[where.draw(st.integers(0, target.numel() - 1))] = bad
    with pytest.raises(ValueError, match=f"^{which} contains 1 NaN or inf"):
        model.predict(obs, action)
    with pytest.raises(ValueError, match=f"^{which} contains"):  # the TensorDict call is a user call too
        model(TensorDict(observation=obs, action=action, batch_size=[rows]))


def test_rollouts_and_imagined_steps_are_never_checked():
    """A diverging imagined state is the model's answer, not an error: rollout takes it as it is."""
    for kind, model in MODELS.items():
        obs = torch.zeros(3, model.state_dim)
        obs[0, 0] = math.inf
        with torch.no_grad():
            states = model.rollout(obs, torch.zeros(4, 3, 1))
        assert states.shape == (5, 3, model.state_dim) and not bool(torch.isfinite(states[:, 0]).all()), kind


def test_planning_checks_its_inputs_once_and_nothing_in_the_rollouts(monkeypatch):
    planner = CEMPlanner(MODELS["cady"], reward, None, spec(), population=20, horizon=4, iterations=3)
    calls = []
    isfinite = torch.isfinite
    monkeypatch.setattr(torch, "isfinite", lambda t: calls.append(t.shape) or isfinite(t))
    _, plan = planner.plan(torch.zeros(2))
    planner.plan(torch.zeros(2), plan)
    assert calls == [torch.Size([2]), torch.Size([2]), torch.Size([4, 1])]  # obs; then obs and plan: no rollout step


# --- planners ----------------------------------------------------------------------------------
PLANNERS = {
    "cem": lambda m: CEMPlanner(m, reward, None, spec(), population=16, horizon=3, iterations=2),
    "mppi": lambda m: MPPIPlanner(m, reward, None, spec(), population=16, horizon=3, iterations=2),
}


@SETTINGS
@given(name=st.sampled_from(sorted(PLANNERS)), kind=st.sampled_from(sorted(MODELS)),
       batch=st.lists(st.integers(1, 3), max_size=2), dtype=st.sampled_from([torch.float16, torch.float32, torch.float64]))
def test_planners_take_any_float_dtype_and_batch(name, kind, batch, dtype):
    model = MODELS[kind]
    planner = PLANNERS[name](model)
    obs = torch.full((*batch, model.state_dim), 0.1, dtype=dtype)
    action, plan = planner.plan(obs, torch.zeros(*batch, 3, 1, dtype=dtype))
    assert action.shape == (*batch, 1) and action.dtype == torch.float32 and plan.shape == (*batch, 3, 1)
    assert bool((action.abs() <= 1).all()) and bool(torch.isfinite(plan).all())
    scores = planner.score(obs, torch.zeros(*batch, 5, 3, 1, dtype=dtype))
    assert scores.shape == (*batch, 5)


@SETTINGS
@given(name=st.sampled_from(sorted(PLANNERS)), which=st.sampled_from(["observation", "plan"]), bad=BAD,
       where=st.data())
def test_planners_refuse_nan_and_inf_observation_and_plan(name, which, bad, where):
    planner = PLANNERS[name](MODELS["cady"])
    obs, plan = torch.zeros(2, 2), torch.zeros(2, 3, 1)
    target = obs if which == "observation" else plan
    target.view(-1)[where.draw(st.integers(0, target.numel() - 1))] = bad
    with pytest.raises(ValueError, match=f"^{which}.* contains 1 NaN or inf"):
        planner.plan(obs, plan)
    with pytest.raises(ValueError, match=f"^{which}.* contains"):
        planner(TensorDict({"observation": obs, planner.plan_key: plan}, batch_size=[2]))


@pytest.mark.parametrize("make, key", [
    (lambda v: CEMPlanner(MODELS["cady"], reward, None, spec(), min_std=v), "min_std"),
    (lambda v: CEMPlanner(MODELS["cady"], reward, None, spec(), elite_ratio=v), "elite_ratio"),
    (lambda v: CEMPlanner(MODELS["cady"], reward, None, spec(), alpha=v), "alpha"),
    (lambda v: CEMPlanner(MODELS["cady"], reward, None, spec(), horizon=v), "horizon"),
    (lambda v: CEMPlanner(MODELS["cady"], reward, None, spec(), population=v), "population"),
    (lambda v: MPPIPlanner(MODELS["cady"], reward, None, spec(), inverse_temperature=v), "inverse_temperature"),
    (lambda v: MPPIPlanner(MODELS["cady"], reward, None, spec(), noise_std=v), "noise_std"),
    (lambda v: MPPIPlanner(MODELS["cady"], reward, None, spec(), noise_correlation=v), "noise_correlation"),
    (lambda v: CADYWorldModel(2, 1, min_logvar=v), "min_logvar"),
    (lambda v: PETSWorldModel(2, 1, max_logvar=v), "max_logvar"),
    (lambda v: Normalizer(2, std_floor=v), "std_floor"),
    (lambda v: CausalStructure.uniform(**NAMES).most_likely(v), "threshold"),
])
def test_hyperparameters_refuse_nan(make, key):
    with pytest.raises(ValueError, match=key):
        make(math.nan)


def data(n=40, dtype=torch.float32, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs, act = torch.randn(n, 2, generator=g, dtype=dtype), torch.randn(n, 1, generator=g, dtype=dtype)
    return TensorDict({"observation": obs, "action": act, ("next", "observation"): obs + 0.1 * act}, [n])


@pytest.mark.parametrize("key", ["epochs", "batch_size", "lr", "tol", "weight_decay"])
def test_fit_settings_refuse_nan(key):
    with pytest.raises(ValueError, match=key):
        fit_world_model(CADYWorldModel(2, 1), data(), progress=False, **{key: math.nan})


@pytest.mark.parametrize("key", ["rho_min", "max_samples", "steps"])
def test_estimation_settings_refuse_nan(key):
    f_c = fitted(CADYWorldModel(**NAMES, structure=CausalStructure.full(**NAMES)))
    with pytest.raises(ValueError, match=key):
        estimate_causal_structure(f_c, data(), **{key: math.nan})


# --- estimation and fitting ------------------------------------------------------------------
@SETTINGS
@given(n=st.integers(2, 30), row=st.data(), column=st.integers(0, 2), bad=BAD, max_samples=st.integers(1, 30),
       seed=st.integers(0, 3))
def test_estimation_refuses_a_nan_row_wherever_the_subsample_falls(n, row, column, bad, max_samples, seed):
    td = data(n)
    key = "observation" if column < 2 else "action"
    td.get(key)[row.draw(st.integers(0, n - 1)), column % 2 if key == "observation" else 0] = bad
    with pytest.raises(ValueError, match=f"^{key} contains 1 NaN or inf"):
        estimate_causal_structure(MODELS_FULL, td, steps=2, max_samples=max_samples, generator=torch.Generator().manual_seed(seed))


def test_estimation_casts_float64_and_refuses_zero_samples():
    single = estimate_causal_structure(MODELS_FULL, data(), steps=4)
    double = estimate_causal_structure(MODELS_FULL, data().apply(lambda t: t.double()), steps=4)
    torch.testing.assert_close(single.probs, double.probs)
    with pytest.raises(ValueError, match="no transitions"):
        estimate_causal_structure(MODELS_FULL, torch.zeros(0, 2), torch.zeros(0, 1))
    with pytest.raises(ValueError, match="^x contains"):
        integrated_gradients(lambda x: x, torch.tensor([[math.nan]]))


def test_fit_casts_float64_and_names_a_next_observation_of_the_wrong_width():
    result = fit_world_model(CADYWorldModel(2, 1), data(dtype=torch.float64), epochs=1, progress=False)
    assert math.isfinite(result.train_losses[0])
    model = fitted(CADYWorldModel(2, 1))
    obs, act = torch.zeros(4, 2), torch.zeros(4, 1)
    for call in (model.fit_normalizers, model.loss):
        with pytest.raises(ValueError, match="next observation must have the observation's shape"):
            call(obs, act, torch.zeros(4, 3))
    bad = TensorDict({"observation": obs, "action": act, ("next", "observation"): torch.zeros(4, 3)}, [4])
    with pytest.raises(ValueError, match="next observation"):
        fit_world_model(model, bad, progress=False)
    nan = data()
    nan["next", "observation"][3, 1] = math.nan
    with pytest.raises(ValueError, match=r"^1 of 40 transitions hold NaN or inf values, the first at index 3 \(next observation s1\)"):
        fit_world_model(model, nan, progress=False)


# --- settings saved with the weights -----------------------------------------------------------
def reload(state):
    buffer = io.BytesIO()
    torch.save(state, buffer)
    buffer.seek(0)
    return torch.load(buffer, weights_only=True)  # the saved settings are plain data


@pytest.mark.parametrize("change, named", [
    (dict(activation="relu"), "activation"),
    (dict(encoder_inputs=["x", "u"]), "encoder_inputs"),
    (dict(min_logvar=-5.0), "min_logvar"),
    (dict(max_logvar=1.0), "max_logvar"),
    (dict(mask_mode="most_likely"), "mask_mode"),
    (dict(hidden_sizes=(4, 4, 4)), "hidden_sizes"),
])
def test_cady_settings_are_saved_with_the_weights_and_checked_on_load(change, named):
    saved = fitted(CADYWorldModel(**NAMES))
    state = reload(saved.state_dict())
    same = CADYWorldModel(**NAMES)
    same.load_state_dict(state)
    assert torch.equal(same.input_normalizer.mean, saved.input_normalizer.mean)
    other = CADYWorldModel(**NAMES, **change)
    before = [t.clone() for t in other.state_dict().values() if isinstance(t, torch.Tensor)]
    with pytest.raises(ValueError, match=f"other settings .*{named}"):
        other.load_state_dict(state)
    after = [t for t in other.state_dict().values() if isinstance(t, torch.Tensor)]
    assert all(torch.equal(a, b) for a, b in zip(before, after))  # refused before anything changed


def test_pets_activation_and_partial_models_are_checked_and_old_state_dicts_named():
    state = reload(PETSWorldModel(2, 1, hidden_sizes=(8,)).state_dict())
    with pytest.raises(ValueError, match="activation: 'silu' in the state dict, 'relu' in this model"):
        PETSWorldModel(2, 1, hidden_sizes=(8,), activation="relu").load_state_dict(state)
    inner = CADYWorldModel(**NAMES)
    state = PartialStateModel(inner, 3, [0, 1]).state_dict()
    with pytest.raises(ValueError, match="activation"):
        PartialStateModel(CADYWorldModel(**NAMES, activation="tanh"), 3, [0, 1]).load_state_dict(state)
    old = {k: v for k, v in inner.state_dict().items() if not k.endswith("_extra_state")}
    with pytest.raises(RuntimeError, match="Missing key.*_extra_state"):  # saved before settings were
        CADYWorldModel(**NAMES).load_state_dict(old)
    CADYWorldModel(**NAMES).load_state_dict(old, strict=False)


def test_names_of_states_and_actions_differ_and_set_probs_compares_structures():
    with pytest.raises(ValueError, match=r"\['x'\] name both"):
        CausalStructure.uniform(state_names=["x", "v"], action_names=["x"])
    with pytest.raises(ValueError, match=r"\['x'\] name both"):
        CADYWorldModel(["x", "v"], ["x"])
    s = CausalStructure.uniform(**NAMES)
    s.set_probs(CausalStructure.full(**NAMES))
    assert bool((s.probs == 1).all())
    with pytest.raises(ValueError, match="are not this structure's"):
        s.set_probs(CausalStructure.full(state_names=["v", "x"], action_names=["u"]))
    with pytest.raises(ValueError, match="shape"):
        s.set_probs(torch.zeros(2, 2))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        s.set_probs(torch.full((3, 2), 1.5))


# --- the unfitted-model warning ---------------------------------------------------------------
def test_an_unfitted_model_warns_once_and_a_fitted_or_loaded_one_never():
    model = CADYWorldModel(**NAMES)
    with pytest.warns(UnfittedModelWarning, match="never fitted") as record:
        model.predict(torch.zeros(2, 2), torch.zeros(2, 1))
        model.predict(torch.zeros(2, 2), torch.zeros(2, 1))
        CEMPlanner(model, reward, None, spec(), population=10, horizon=2, iterations=1).plan(torch.zeros(2))
    assert len(record) == 1
    for make in (lambda: CADYWorldModel(**NAMES, structure=CausalStructure.full(**NAMES)),
                 lambda: PETSWorldModel(2, 1, ensemble_size=2, hidden_sizes=(4,))):
        with pytest.warns(UnfittedModelWarning):  # planning and estimating an unfitted model warn too
            m = make()
            if isinstance(m, CADYWorldModel):
                estimate_causal_structure(m, data(), steps=2)
            else:
                CEMPlanner(m, reward, None, spec(), population=10, horizon=2, iterations=1).plan(torch.zeros(2))
    loaded = CADYWorldModel(**NAMES)
    loaded.load_state_dict(fitted(CADYWorldModel(**NAMES)).state_dict())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fitted(CADYWorldModel(**NAMES)).predict(torch.zeros(2, 2), torch.zeros(2, 1))
        loaded.predict(torch.zeros(2, 2), torch.zeros(2, 1))
        warnings.filterwarnings("ignore", category=UnfittedModelWarning)  # the quiet way for benchmarks
        CADYWorldModel(**NAMES).predict(torch.zeros(2, 2), torch.zeros(2, 1))


@SETTINGS
@given(sizes=st.lists(st.one_of(st.integers(-3, 40), st.floats(-3, 40), st.just(math.nan), st.booleans()), max_size=4))
def test_hidden_widths_are_positive_integers_or_refused_by_name(sizes):
    good = all(not isinstance(h, bool) and h == h and float(h).is_integer() and h >= 1 for h in sizes)
    for make in (lambda: CADYWorldModel(**NAMES, hidden_sizes=sizes),
                 lambda: PETSWorldModel(2, 1, ensemble_size=1, hidden_sizes=sizes)):
        if good:
            assert make().hidden_sizes == tuple(int(h) for h in sizes)
        else:
            with pytest.raises(ValueError, match=r"hidden_sizes\[\d\] must be an integer in \[1, inf\]"):
                make()
