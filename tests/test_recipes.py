"""In-process smoke runs of the recipes with tiny overrides, and the resume contract."""
import json
import math
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from tensordict import TensorDict

RECIPES = Path(__file__).resolve().parents[1] / "recipes"
sys.path.insert(0, str(RECIPES))
import cady_mbrl  # noqa: E402
import config_schema  # noqa: E402
import run_folder as RF  # noqa: E402
from evaluation import gl_backend  # noqa: E402

TINY = [
    "trials=2", "task.random_steps=60", "task.max_steps=25", "planner.population=40", "planner.horizon=5",
    "planner.iterations=2", "fit.epochs=2", "progress=false", "eval.episodes=0", "eval.render=false",  # eval: its own tests below
]
CADY_TINY = ["model.ig_samples=200", "model.ig_steps=8"]


def config(run_dir, *overrides, name="cartpole"):
    tiny = TINY if "model=pets" in overrides else TINY + CADY_TINY
    with initialize_config_dir(config_dir=str(RECIPES / "config"), version_base=None):
        return compose(config_name=name, overrides=[*tiny, f"run_dir={run_dir}", *overrides])


def scores(rows):
    return [{k: v for k, v in r.items() if not k.startswith("time/")} for r in rows]


def test_cartpole_smoke_without_logger(tmp_path):
    results = cady_mbrl.train(config(tmp_path, "logger.backend=none"))
    assert len(results["returns"]) == 3  # trial 0 (random) + 2 planner trials
    for name in ("config.yaml", "metrics.csv", "metrics.json", "learning_curve.png", "structure.png", "checkpoint.pt"):
        assert (tmp_path / name).stat().st_size > 0, name
    rows = json.loads((tmp_path / "metrics.json").read_text())
    assert 0.0 <= rows[-1]["causal/auroc"] <= 1.0
    assert math.isfinite(rows[-1]["model/nll_heldout"]) and rows[-1]["time/plan_ms_per_action"] > 0


def test_an_unknown_planning_objective_is_refused_before_anything_is_written(tmp_path):
    with pytest.raises(ValueError, match=r"no planning objective 'tall'; choose 'reward' .*'upright'"):
        cady_mbrl.train(config(tmp_path / "run", "planner.objective=tall"))
    assert not (tmp_path / "run").exists()


def test_cartpole_ranks_its_candidates_by_default_and_the_robustness_runs_keep_the_paper_setting():
    # Cartpole's recipe plans on the ranked objective and attributes trial 0's random transitions
    # (docs/cartpole_ablation.md); other tasks keep the env's reward and every transition; the
    # robustness experiments train the paper's setting, PETS with CADY's key null.
    import utils_cady_mbrl as U

    default = U.compose_recipe("cartpole", [])
    assert (default.planner.objective, default.model.ig_data) == ("upright", "random")
    pusher = U.compose_recipe("pusher", [])
    assert (pusher.planner.objective, pusher.model.ig_data) == ("reward", "all")
    with initialize_config_dir(config_dir=str(RECIPES / "config"), version_base=None):
        train = compose(config_name="robustness").perturbation.train.cartpole
    for name, overrides in train.items():
        cfg = U.compose_recipe("cartpole", list(overrides))
        assert cfg.planner.objective == "reward", name
        assert cfg.model.ig_data == (None if cfg.model.name == "pets" else "all"), name


def test_structure_from_the_random_transitions_only(tmp_path):
    probs = {}
    for which in ("all", "random"):
        cady_mbrl.train(config(tmp_path / which, "logger.backend=none", f"model.ig_data={which}"))
        probs[which] = RF.load_checkpoint(tmp_path / which / "checkpoint.pt")["f_d"]["structure.probs"]
    assert not torch.equal(probs["all"], probs["random"])  # trial 2 attributes 60 of its 85 transitions
    with pytest.raises(config_schema.ConfigError, match=r"model.ig_data: must be one of"):
        cady_mbrl.train(config(tmp_path / "bad", "model.ig_data=some"))


def test_cartpole_smoke_with_wandb_offline(tmp_path, monkeypatch):
    pytest.importorskip("wandb")
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.delenv("WANDB_API_KEY", raising=False)
    cady_mbrl.train(config(tmp_path, "logger.backend=wandb", "trials=1"))
    runs = list((tmp_path / "wandb").glob("offline-run-*"))
    assert runs, "no offline wandb run written"
    assert any(p.suffix == ".wandb" for p in runs[0].iterdir())


def test_resume_gives_the_same_metrics(tmp_path):
    full = cady_mbrl.train(config(tmp_path / "full", "logger.backend=csv"))
    cady_mbrl.train(config(tmp_path / "cut", "logger.backend=csv", "stop_after_trial=1"))
    partial = json.loads((tmp_path / "cut" / "metrics.json").read_text())
    assert len(partial) == 2
    resumed = cady_mbrl.train(config(tmp_path / "cut", "logger.backend=csv", "resume=true"))
    assert scores(resumed["rows"]) == scores(full["rows"])
    assert resumed["structure"] == full["structure"]


def test_cartpole_smoke_with_pets(tmp_path):
    results = cady_mbrl.train(config(tmp_path, "model=pets", "logger.backend=none", "trials=1", "planner.particles=2", "fit.epochs=1"))
    assert len(results["returns"]) == 2 and results["structure"] is None
    rows = json.loads((tmp_path / "metrics.json").read_text())
    assert "causal/auroc" not in rows[-1] and math.isfinite(rows[-1]["model/nll_heldout"])


def test_refits_within_a_trial_add_every_step_to_the_buffer_once(tmp_path):
    """fit.every_steps: a refit after each 10 steps of an episode that goes on (mbrl-lib's every 50);
    the steps it trained on are in the buffer once, and the optimiser took the extra steps."""
    every = config(tmp_path / "every", "model=pets", "model.preset=pets_s", "logger.backend=none", "fit.every_steps=10")
    once = config(tmp_path / "once", "model=pets", "model.preset=pets_s", "logger.backend=none")
    rows_every, rows_once = cady_mbrl.train(every)["rows"], cady_mbrl.train(once)["rows"]
    steps = 60  # task.random_steps
    for row in rows_every[1:]:
        length = int(row["train/episode_length"])
        steps += length
        assert row["train/env_steps"] == steps  # nothing added twice, nothing lost
        assert row.get("model/refits_within_trial", 0) == (length - 1) // 10
    assert all("model/refits_within_trial" not in row for row in rows_once)

    def adam_steps(run_dir):
        state = RF.load_checkpoint(run_dir / "checkpoint.pt")["optim"]["d"]["state"]
        return int(next(iter(state.values()))["step"])

    assert any(row.get("model/refits_within_trial", 0) for row in rows_every)  # these episodes run past 10 steps
    assert adam_steps(tmp_path / "every") > adam_steps(tmp_path / "once")


@pytest.mark.parametrize("members", [1, 2])
def test_pusher_smoke(tmp_path, members):
    """The partial-state model with a single and a two-member f^C (and then a two-member f^D,
    planned optimistically over its members, with a bonus where they disagree on the object)."""
    optimistic = [] if members == 1 else ["model.members=2", "model.member_propagation=tsinf", "planner.particles=2",
                                          "planner.particle_reduction=max", "planner.exploration_weight=1.0",
                                          "planner.exploration_variables=[obj_x,obj_y]"]
    results = cady_mbrl.train(config(tmp_path, "logger.backend=none", "task.random_steps=30",
                                     f"model.contribution_members={members}", *optimistic, name="pusher"))
    assert len(results["returns"]) == 3
    saved = RF.load_checkpoint(tmp_path / "checkpoint.pt")
    assert saved["f_d"]["world_model._extra_state"]["settings"]["members"] == members
    rows = json.loads((tmp_path / "metrics.json").read_text())
    assert all(r["train/return"] < 0 for r in rows)  # Pusher-v5's own (negative) reward
    assert "causal/auroc" not in rows[-1] and (tmp_path / "structure.png").exists()
    if members == 1:
        pusher_ceiling_reads(tmp_path, rows)


def pusher_ceiling_reads(run_dir, rows):
    """benchmarks/pusher_runs.py on a tiny Pusher run: the training episodes' terms, the last
    f^D's open-loop errors and the refit with one more episode, all read from the run folder."""
    sys.path.insert(0, str(RECIPES.parent / "benchmarks"))
    import utils_cady_mbrl as U
    from pusher_runs import handover, object_motion, open_loop, refit_with, run_terms
    from torchrl_cady.envs import get_task

    figures = run_terms(run_dir, (1, 2))
    assert figures["return"] == pytest.approx([r["train/return"] for r in rows[1:]], abs=1e-4)
    assert figures["return"] == pytest.approx([sum(t) for t in zip(*(figures[k] for k in ("near", "dist", "control")))])
    with pytest.raises(ValueError, match=r"planner trial 3 is not in its replay buffer \(80 steps: trials 1-2\)"):
        run_terms(run_dir, (2, 3))
    # ... and replays the last episode through the last f^D: its one-step error is predict's
    errors = open_loop(run_dir, horizon=5, every=3)
    assert errors["windows"] == len(range(0, 25 - 5 + 1, 3)) and errors["after_steps"] == [1, 5]
    assert len(errors["tip"]) == len(errors["object"]) == 2
    ckpt = RF.load_checkpoint(run_dir / "checkpoint.pt")
    _, f_d = U.make_world_models(config(run_dir, name="pusher"), get_task("pusher"))
    f_d.load_state_dict(ckpt["f_d"])
    data = ckpt["buffer"]["data"]
    starts = list(range(55, 75, 3))  # the last episode: steps 55-79 (30 random, then 25 per trial)
    with torch.no_grad():
        _, loc, _ = f_d.predict(data["observation"][starts], data["action"][starts])
    tip = (loc[:, 14:17] - data["next"]["observation"][starts, 14:17]).norm(dim=-1).mean().item()
    assert errors["tip"][0] == pytest.approx(tip, rel=1e-5)
    # ... and the object's one-step motion: predict's mean displacement against a known one
    obs, act = data["observation"][starts], data["action"][starts]
    assert object_motion(f_d, obs, act, obs) is None  # the object never moves
    after = obs.clone()
    after[:, 17] += 0.01  # 1 cm along x, every transition
    predicted = loc[:, 17:19] - obs[:, 17:19]
    motion = object_motion(f_d, obs, act, after)
    assert motion["count"] == len(starts)
    assert motion["cosine"] == pytest.approx((predicted[:, 0] / predicted.norm(dim=-1)).median().item(), rel=1e-4)
    assert motion["length"] == pytest.approx((predicted.norm(dim=-1) / 0.01).median().item(), rel=1e-4)
    # refit_with: one more (saved) episode in the refit, scored on another
    episodes = {}
    for name, part in (("train", slice(30, 55)), ("test", slice(55, 80))):
        episodes[name] = run_dir / f"{name}.pt"
        torch.save({"observation": data["observation"][part], "action": data["action"][part],
                    "next": {"observation": data["next"]["observation"][part]}}, episodes[name])
    before = (run_dir / "checkpoint.pt").read_bytes()
    refits = refit_with(run_dir, episodes["train"], episodes["test"], horizon=5, plan_seeds=(7, 8), steps=6)
    assert set(refits) == {"buffer", "buffer + train"} and refits["buffer"]["windows"] == 7
    assert refits["buffer"]["tip"] != refits["buffer + train"]["tip"]  # the second fit saw 25 more transitions
    assert (run_dir / "checkpoint.pt").read_bytes() == before  # the run folder is only read
    # ... and each refitted f^D plans with the run's planner: the episodes' rewards are the objective's
    for fit in refits.values():
        assert len(fit["planned"]) == 2
        for row in fit["planned"]:
            assert row["return"] == pytest.approx(row["near"] + row["dist"] + row["control"], abs=1e-4)
            assert row["object_goal_start"] > 0 and row["return"] != row["zero_action"]
    starts = [row["object_goal_start"] for row in refits["buffer"]["planned"]]
    assert starts == [row["object_goal_start"] for row in refits["buffer + train"]["planned"]]  # the same seeds
    assert starts[0] != starts[1]
    # handover: f^D alone, then handed to the simulator at step T and the other way round
    judged = handover(run_dir, (7,), (0, 3), steps=6, values_every=2, samples=3)
    rows = {(row["order"], row["at"]): row for row in judged}
    assert list(rows) == [("learned", None), ("learned -> simulator", 0), ("simulator -> learned", 0),
                          ("learned -> simulator", 3), ("simulator -> learned", 3)]
    alone, simulator = rows["learned", None], rows["learned -> simulator", 0]
    assert rows["simulator -> learned", 0]["tip_object"] == alone["tip_object"]  # handed over before the first step
    for first, handed in ((alone, rows["learned -> simulator", 3]), (simulator, rows["simulator -> learned", 3])):
        assert handed["tip_object"][:3] == first["tip_object"][:3]  # the first planner's steps, to the digit
        assert handed["tip_object"][3:] != first["tip_object"][3:]  # ... then the other's
    assert alone["tip_object"] != simulator["tip_object"] and len(alone["object_goal"]) == 6
    for row in rows.values():
        assert row["return"] == pytest.approx(row["near"] + row["dist"] + row["control"], abs=1e-4)
    # ... every second step's plan judged by both models, by whichever planner chose it
    assert [(v["step"], v["planner"]) for v in rows["learned -> simulator", 3]["values"]] == [
        (0, "learned"), (2, "learned"), (4, "simulator")]
    assert all(math.isfinite(v[key]) for row in judged for v in row["values"] for key in v if key not in ("step", "planner"))
    for v in rows["learned", None]["values"]:  # the object-goal distance now: the episode's before that step
        assert v["object_goal_now"] == pytest.approx((alone["object_goal"][v["step"] - 1] if v["step"] else
                                                      alone["object_goal_start"]), abs=1e-4)
    unjudged = handover(run_dir, (7,), (0, 3), steps=6, values_every=None)  # the judging leaves the episodes alone
    assert [row["tip_object"] for row in unjudged] == [row["tip_object"] for row in rows.values()]
    assert all(row["values"] == [] for row in unjudged)


def test_cartpole_smoke_with_mppi(tmp_path):
    results = cady_mbrl.train(config(tmp_path, "logger.backend=none", "trials=1", "planner.name=mppi"))
    assert len(results["returns"]) == 2


def test_evaluation_episodes_leave_training_unchanged(tmp_path):
    """Evaluation has its own seeds and restores the RNG state: training is the same with and without it."""
    plain = cady_mbrl.train(config(tmp_path / "plain", "logger.backend=none", "eval.episodes=0"))
    evaluated = cady_mbrl.train(config(tmp_path / "eval", "logger.backend=none", "eval.episodes=2"))
    drop = lambda rows: [{k: v for k, v in r.items() if not k.startswith(("time/", "eval/"))} for r in rows]  # noqa: E731
    assert drop(evaluated["rows"]) == drop(plain["rows"]) and evaluated["structure"] == plain["structure"]
    assert "eval/return" not in plain["rows"][-1]
    returns = [r["eval/return"] for r in evaluated["rows"][1:]]
    assert all(math.isfinite(x) and 0 < x <= 25 for x in returns)  # cartpole: 1 per step, 25-step episodes here
    assert "eval/return" not in evaluated["rows"][0]  # trial 0 is random actions: nothing to evaluate


@pytest.mark.parametrize("name", ["inverted_pendulum", "reacher", "point_maze", "fetch_reach"])
def test_new_task_smoke(tmp_path, name):
    """The registry's MuJoCo and robotics tasks through the recipe, with CADY's class defaults (no preset)."""
    results = cady_mbrl.train(config(tmp_path, "logger.backend=none", "trials=1", "task.random_steps=30",
                                     "task.max_steps=12", "eval.episodes=2", "eval.render=false", name=name))
    row = results["rows"][-1]
    assert math.isfinite(row["eval/return"]) and math.isfinite(row["model/nll_heldout"])
    assert row["time/plan_ms_per_action"] > 0 and row["time/eval_s"] > 0
    if name in ("point_maze", "fetch_reach"):
        assert 0.0 <= row["eval/success"] <= 1.0
    else:
        assert "eval/success" not in row
    if name in ("inverted_pendulum", "point_maze"):  # tasks with a true graph
        assert 0.0 <= row["causal/auroc"] <= 1.0


def test_final_episode_is_rendered_or_skipped_with_a_message(tmp_path, capsys, monkeypatch):
    """In the run folder and in wandb (offline here) where MuJoCo can render; one message where not."""
    pytest.importorskip("wandb")
    import utils_cady_mbrl as U

    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.delenv("WANDB_API_KEY", raising=False)
    cady_mbrl.train(config(tmp_path, "logger.backend=wandb", "trials=1", "task.random_steps=30", "task.max_steps=10",
                           "eval.episodes=1", "eval.render=true", name="inverted_pendulum"))
    gif = tmp_path / "final_episode.gif"
    if gl_backend() is None:
        assert not gif.exists() and "rendering skipped" in capsys.readouterr().out
    else:
        from PIL import Image

        with Image.open(gif) as image:
            assert image.n_frames >= 2 and image.size == (240, 240)
        assert list((tmp_path / "wandb").glob("offline-run-*/files/media/videos/eval/*.gif"))


def test_mask_mode_default_and_configs_written_before_the_option(tmp_path):
    import utils_cady_mbrl as U
    from omegaconf import OmegaConf

    cfg = config(tmp_path)
    task = U.resolve_task(cfg)
    assert U.make_world_models(cfg, task)[1].mask_mode == "expected"  # the recipes' default, the class's
    old = OmegaConf.to_container(cfg, resolve=True)
    del old["model"]["mask_mode"]  # a checkpoint's config from before the option: those runs sampled masks
    assert U.make_world_models(config_schema.recipe_config(old), task)[1].mask_mode == "sample"


def test_the_refits_keep_the_constant_rate_unless_the_config_says(tmp_path):
    """``fit.lr_schedule`` reaches every refit; the recipes' configs say ``constant`` (the
    library's default decays), and a config written before the key ran at a constant rate."""
    import utils_cady_mbrl as U
    from omegaconf import OmegaConf

    assert U.fit_kwargs(config(tmp_path))[0]["lr_schedule"] == "constant"
    assert U.fit_kwargs(config(tmp_path, "fit=paper"))[0]["lr_schedule"] == "constant"
    cfg = config(tmp_path, "fit.lr_schedule=cosine")
    assert U.fit_kwargs(cfg)[0]["lr_schedule"] == "cosine"
    old = OmegaConf.to_container(cfg, resolve=True)
    del old["fit"]["lr_schedule"]
    assert U.fit_kwargs(config_schema.recipe_config(old))[0]["lr_schedule"] == "constant"


def test_contribution_widths_are_f_d_s_unless_given(tmp_path):
    import utils_cady_mbrl as U

    cfg = config(tmp_path)
    task = U.resolve_task(cfg)
    widths = [tuple(m.hidden_sizes) for m in U.make_world_models(cfg, task)]
    assert widths == [(3, 3, 3), (3, 3, 3)]  # the preset for both: the paper's f^C is a copy of f^D
    cfg = config(tmp_path, "model.contribution_hidden_sizes=[24,24]")
    widths = [tuple(m.hidden_sizes) for m in U.make_world_models(cfg, task)]
    assert widths == [(24, 24), (3, 3, 3)]


def test_the_planner_propagates_what_the_config_says(tmp_path):
    import utils_cady_mbrl as U

    for overrides, expected in [((), "sample"), (("planner.propagation=mean",), "mean")]:
        cfg = config(tmp_path, *overrides)
        task = U.resolve_task(cfg)
        env = task.make_env(seed=0)
        planner = U.make_planner(cfg, U.make_world_models(cfg, task)[1], task, env.action_spec)
        assert planner.propagation == expected


def test_the_planner_correlates_its_noise_as_the_config_says(tmp_path):
    """``planner.noise_correlation`` reaches either planner; null, each keeps its own default."""
    import utils_cady_mbrl as U

    for overrides, expected in [((), 0.0), (("+planner.noise_correlation=0.8",), 0.8),
                                (("planner.name=mppi",), 0.4), (("planner.name=mppi", "+planner.noise_correlation=0.6"), 0.6)]:
        cfg = config(tmp_path, *overrides)
        task = U.resolve_task(cfg)
        planner = U.make_planner(cfg, U.make_world_models(cfg, task)[1], task, task.make_env(seed=0).action_spec)
        assert planner.noise_correlation == expected
    with pytest.raises(config_schema.ConfigError, match=r"planner.noise_correlation: noise_correlation must lie in \[0, 1\)"):
        config_schema.checked(config(tmp_path, "planner.noise_correlation=1.0"))


def test_the_planner_explores_the_variables_the_config_names(tmp_path):
    """``planner.exploration_variables`` are names of the task's observation (Pusher's object is at
    entries 17, 18 of 23, goal included); an unknown one is refused before the run folder exists."""
    import utils_cady_mbrl as U

    cfg = U.compose_recipe("pusher", ["model.members=2", "model.member_propagation=tsinf", "planner.particles=2",
                                      "planner.exploration_weight=1.5", "planner.exploration_variables=[obj_x,obj_y]"])
    task = U.resolve_task(cfg)
    planner = U.make_planner(cfg, U.make_world_models(cfg, task)[1], task, task.make_env(seed=0).action_spec)
    assert (planner.exploration_weight, planner.exploration_dims) == (1.5, [17, 18])
    cfg = config(tmp_path / "run", "planner.particles=2", "planner.exploration_weight=1.0",
                 "planner.exploration_variables=[theta,omega]")
    with pytest.raises(ValueError, match=r"\['omega'\] are not variables of task 'cartpole'"):
        cady_mbrl.train(cfg)
    assert not (tmp_path / "run").exists()


def test_shadow_estimator_fits_f_c_with_shadow_inputs_at_f_d_s_widths(tmp_path):
    """``model.estimator=shadow``: f^C reads the real inputs and 3 shadow copies of each variable
    at f^D's widths (the preset), f^D and the logged structure only the real ones; on a task that
    passes observation entries through (Reacher's target), only the modelled states get shadows."""
    import utils_cady_mbrl as U
    from torchrl_cady import fit_cady
    from torchrl_cady.causal import shadow_names

    cfg = config(tmp_path / "run", "logger.backend=none", "model.estimator=shadow", "trials=1")
    task = U.resolve_task(cfg)
    f_c, f_d = U.make_world_models(cfg, task)
    assert f_c.structure.action_names == (*task.action_names, *shadow_names(task.state_names, task.action_names))
    assert tuple(f_c.hidden_sizes) == tuple(f_d.hidden_sizes) == (3, 3, 3)
    results = cady_mbrl.train(cfg)
    structure = torch.tensor(results["structure"])
    assert structure.shape == (5, 4) and bool(((structure >= 0.02) & (structure <= 0.98)).all())
    reacher = U.compose_recipe("reacher", ["model.estimator=shadow"])
    task = U.resolve_task(reacher)
    f_c, f_d = U.make_world_models(reacher, task)
    n, p = len(task.state_names), len(task.action_names)
    assert task.observation_dim > n and len(f_c.structure.action_names) == p + 3 * (n + p)
    g = torch.Generator().manual_seed(0)
    obs, act = torch.randn(64, task.observation_dim, generator=g), torch.rand(64, p, generator=g) * 2 - 1
    data = TensorDict({"observation": obs, "action": act, ("next", "observation"): obs + 0.01}, [64])
    result = fit_cady(f_c, f_d, data, fit=dict(epochs=1), estimate=dict(estimator="shadow", max_samples=32, steps=2),
                      generator=g)
    assert result.structure.probs.shape == (n + p, n) and result.structure.action_names == task.action_names


@pytest.mark.parametrize("model, method", [("cady", "reestimate"), ("pets", "finetune")])
def test_adaptation_within_planner_trials_logs_its_alarms_and_refits(tmp_path, model, method):
    """adapt.enabled: the detector watches each collector batch; at a rate this high it alarms,
    and an alarm's window (5 steps) is refitted on within the episode when the episode goes on."""
    extra = ["model=pets", "model.preset=pets_s", "planner.particles=2", "fit.epochs=1"] if model == "pets" else []
    cfg = config(tmp_path, *extra, "logger.backend=none", "collect_chunk=5", "adapt.enabled=true",
                 f"adapt.method={method}", "adapt.window=5", "adapt.false_alarm_rate=0.3", "adapt.epochs=2",
                 "adapt.calibration_steps=40", "adapt.block=5")
    rows = cady_mbrl.train(cfg)["rows"]
    for row in rows[1:]:
        assert row["adapt/adaptations"] <= row["adapt/alarms"]
        assert (row["adapt/fit_seconds"] > 0) == (row["adapt/adaptations"] > 0)
    assert sum(row["adapt/adaptations"] for row in rows[1:]) >= 1
    assert "adapt/alarms" not in rows[0]  # the random trial plans nothing


@pytest.mark.parametrize("override, message", [
    ("adapt.false_alarm_rate=1.5", r"adapt.false_alarm_rate: must be a finite number in \(0.0, 1.0\), got 1.5"),
    ("adapt.window=0", r"adapt.window: must be an integer in \[1, inf\], got 0"),
    ("adapt.clip=0.25", r"adapt.clip: must be above adapt.drift \(0.5\), got 0.25"),
    ("adapt.method=guess", "adapt.method: must be one of"),
])
def test_bad_adapt_settings_are_refused_before_anything_is_written(tmp_path, override, message):
    with pytest.raises(ValueError, match=message):
        cady_mbrl.train(config(tmp_path / "run", override))
    assert not (tmp_path / "run").exists()


def test_reestimation_needs_cady(tmp_path):
    with pytest.raises(ValueError, match="adapt.method: reestimate needs CADY's f"):
        cady_mbrl.train(config(tmp_path / "run", "model=pets", "adapt.enabled=true"))


def test_the_adapter_skips_faults_of_the_world_and_refits_the_window_after_an_alarm():
    """A transition with a NaN (a sensor dropout, cut from the buffer by world_faults) is no evidence
    about the dynamics: the detector never sees it. After an alarm, f^D is refitted in place once
    ``window`` transitions from the estimated onset are in."""
    import adaptation as A
    from torchrl_cady import CADYWorldModel, fit_world_model
    from torchrl_cady.adaptation import ChangeDetector

    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)

    def transitions(n, gain):
        obs, act = torch.randn(n, 2, generator=g), torch.randn(n, 1, generator=g)
        return TensorDict({"observation": obs, "action": act,
                           ("next", "observation"): obs + 0.1 * gain * act + 0.01 * torch.randn(n, 2, generator=g)}, [n])

    f_d = CADYWorldModel(state_names=["x", "v"], action_names=["u"])
    fit_world_model(f_d, transitions(400, 1.0), epochs=8, progress=False, generator=g)
    detector = ChangeDetector(f_d, false_alarm_rate=1e-3)
    detector.calibrate(transitions(600, 1.0), generator=g)
    adapter = A.EpisodeAdapter(detector, None, f_d, method="finetune", window=20, fit=dict(epochs=2), generator=g)
    calm = transitions(30, 1.0)
    calm["next", "observation"][5, 1] = float("nan")
    adapter(calm)
    assert adapter.steps == 29 and not adapter.adaptations
    before = [p.detach().clone() for p in f_d.parameters()]
    for chunk in transitions(60, -1.0).split(10):  # the gain reversed from here
        adapter(chunk)
    assert adapter.alarm_steps and adapter.alarm_steps[0] >= 29
    assert len(adapter.adaptations) >= 1 and adapter.adaptations[0]["step"] >= adapter.alarm_steps[0] + 1
    assert any(not torch.equal(a, b) for a, b in zip(before, f_d.parameters()))
