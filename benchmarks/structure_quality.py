"""How good is f^D behind a causal mask, and how well calibrated is the estimated p?

    python benchmarks/structure_quality.py gap --seeds 2
    python benchmarks/structure_quality.py gap --systems trig8 --widths 3,3,3 32,32 --encoders dense per_feature
    python benchmarks/structure_quality.py calibration --seeds 3 --estimators paper noise_floor shadow [--members 5]
    python benchmarks/structure_quality.py stopping --systems cartpole linear4 trig8 --batch-size 8
    python benchmarks/structure_quality.py agreement --systems cartpole trig8 --widths default --refits 5
    python benchmarks/structure_quality.py strength --systems cartpole diff_drive linear4 trig8 product12 --seeds 4

Systems: the synthetic systems of ``torchrl_cady.testing`` (known sparse graphs, i.i.d.
uniform transitions), the registry's tasks with a true graph (cartpole, diff_drive) on
random-action transitions, and ``cartpole_box``: Cartpole's true dynamics on states drawn
uniformly from a box (:data:`CARTPOLE_BOX`) with uniform random actions, one step from each (no
episodes, so the velocities are not collinear as a push makes them in an episode). Every model
of one system and seed sees the same training and held-out transitions and the same fitting
budget (fixed epochs, no early stop unless ``--tol``).

``gap``: held-out one-step error of f^C (fully wired) and of f^D with the TRUE graph as a fixed
mask (``mask_mode="most_likely"`` on ``CausalStructure.from_adjacency(truth)``), per encoder and
width. The error is the normalised MSE of the predicted mean delta: per output, the MSE over the
held-out variance of that output's delta, averaged over outputs (1 - R^2), so every output counts
the same whatever its units. ``ratio`` = f^D / f^C; at 1.1 or less the mask costs f^D nothing.

``calibration``: fit f^C, estimate p with each estimator, score it against the truth: mean p of the
non-edges, the smallest p of an identifiable true edge, the SHD of the p > 0.5 graph, AUROC.
``shadow`` fits a second f^C, on the same data with ``--shadow-copies`` shadow inputs
(``with_shadow_inputs``), the plain f^C's widths and members, and estimates from it.

``agreement``: ``--refits`` fits of f^C on the same data (other initialisations and minibatch
orders), each attributed on the same transitions; per entry, two statistics a "does it exist"
estimator could threshold: the magnitude (mean |IG| over samples, averaged over refits: what
``noise_floor`` divides by the noise) and the refits' agreement (the correlation over samples of
two refits' signed per-sample IG, averaged over pairs: a real dependence is the same function in
every refit, a spurious one need not be). Reports the smallest value on an identifiable edge and
the largest and median on a non-edge.

``strength``: how strong each true edge is in the benchmark's data, with no model fitted: the
mean ``|IG|`` of the TRUE dynamics' delta (in the normalised units f^C is fitted and attributed
in) per edge, and that over the strongest parent of the same output. An edge a few percent of its
output's scale is one a fit's error can hide; the task's ``weak_edges`` are the ones no estimator
is asked to find.

``stopping``: one from-scratch f^C fit over the whole budget, the held-out error after every
epoch; each ``--patience`` rule (``fit_world_model(tol=..., patience=...)``) is read off the same
loss trajectory: where it stops, and its error there over the error after every epoch.

Prints one JSON line per row (``--json`` writes them all to a file too), then the tables, and as
its last line one JSON object: ``{"part", "rows", "gap_ratio_max", "nonedge_p_max", "ident_p_min",
"agreement_ident_min", "agreement_nonedge_max", "strength_ident_min", "strength_dynamics_error_max",
"seconds"}`` (the figures of the tables, ``null`` where the part has none). ``--smoke`` (CI): one
small synthetic system, one seed, tiny data and budget, both parts.
"""
from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch
from tensordict import TensorDict

from torchrl_cady.causal import (CausalStructure, attributions_and_null, estimate_causal_structure, shadow_names,
                                 with_shadow_inputs)
from torchrl_cady.envs import get_task
from torchrl_cady.testing import SYSTEMS
from torchrl_cady.envs.cartpole import cartpole_dynamics  # noqa: E402
from torchrl_cady.envs.diff_drive import diff_drive_dynamics  # noqa: E402
from torchrl_cady.world_models import CADY_PRESETS, LR_SCHEDULES, CADYWorldModel, fit_world_model  # noqa: E402
from torchrl_cady.world_models.common import Normalizer  # noqa: E402

ENV_TASKS = ("cartpole", "diff_drive")
#: ``cartpole_box``'s states: uniform in +- these (x, x_dot, theta, theta_dot); theta within the
#: env's termination angle (0.21 rad), x within its track.
CARTPOLE_BOX = (2.4, 2.0, 0.2, 2.0)
# f^C's architecture per env task, as in benchmarks/causal_discovery.py (diff_drive reads all five
# inputs, not its position-dropping preset, so that x and y have rows to reject).
ENV_MODELS = {"cartpole": CADY_PRESETS["cartpole"], "diff_drive": dict(hidden_sizes=(20, 20))}
# The env tasks' true one-step dynamics (next observation from observation and action), for ``strength``.
ENV_DYNAMICS = {"cartpole": cartpole_dynamics, "diff_drive": diff_drive_dynamics}


class System:
    """Names, true graph, weak edges and a transition source of one benchmark system."""

    def __init__(self, name: str):
        self.name = name
        if name in SYSTEMS:
            s = SYSTEMS[name]
            self.states, self.actions, self.truth, self.weak = s.state_names, s.action_names, s.graph, s.weak_edges
            self._sample = lambda count, seed: s.transitions(count, generator=torch.Generator().manual_seed(seed))
            self.model, self.delta = {}, s.delta
        elif ":" in name or "-v" in name:  # a gymnasium id: no known graph, for ``stopping`` only
            from torchrl.envs import GymEnv

            env = GymEnv(name)
            n, p = env.observation_spec["observation"].shape[-1], env.action_spec.shape[-1]
            self.states, self.actions = tuple(f"s{i}" for i in range(n)), tuple(f"a{i}" for i in range(p))
            self.truth, self.weak, self.model, self.delta = None, (), {}, None
            self._sample = lambda count, seed: _random_env_transitions(GymEnv(name), count, seed)
        else:
            box = name == "cartpole_box"  # Cartpole's graph and dynamics, on uncorrelated states
            env_name = "cartpole" if box else name
            task = get_task(env_name)
            self.states, self.actions = task.state_names, task.action_names
            self.truth, self.weak = task.true_graph(), task.weak_edges
            self._sample = (_cartpole_box_transitions if box
                            else lambda count, seed: _random_env_transitions(task, count, seed))
            self.model = ENV_MODELS[env_name]
            self.delta = lambda obs, action, step=ENV_DYNAMICS[env_name]: step(obs, action) - obs

    def data(self, count: int, seed: int) -> TensorDict:
        return self._sample(count, seed)

    @property
    def names(self) -> dict:
        return dict(state_names=self.states, action_names=self.actions)


def _random_env_transitions(task, count: int, seed: int) -> TensorDict:
    """Random-action transitions of a registry task (or of an env already made)."""
    if hasattr(task, "make_env"):
        env = task.make_env(seed=seed)
    else:
        env = task
        env.set_seed(seed)
    torch.manual_seed(seed)
    td = env.rollout(count, break_when_any_done=False)
    return TensorDict({"observation": td["observation"], "action": td["action"],
                       ("next", "observation"): td["next", "observation"]}, [count])


def _cartpole_box_transitions(count: int, seed: int) -> TensorDict:
    """``count`` one-step transitions of Cartpole's true dynamics from states uniform in
    :data:`CARTPOLE_BOX`, with uniform random actions in [-1, 1]."""
    g = torch.Generator().manual_seed(seed)
    obs = (torch.rand(count, 4, generator=g) * 2 - 1) * torch.tensor(CARTPOLE_BOX)
    action = torch.rand(count, 1, generator=g) * 2 - 1
    return TensorDict({"observation": obs, "action": action, ("next", "observation"): cartpole_dynamics(obs, action)},
                      [count])


def normalised_mse(model, data: TensorDict) -> float:
    """Mean over outputs of MSE(predicted mean delta) / Var(delta) on ``data``."""
    obs, action, next_obs = data["observation"], data["action"], data["next", "observation"]
    with torch.no_grad():
        loc = model.predict(obs, action)[1]
    delta = next_obs - obs
    mse = (loc - next_obs).square().mean(0)
    return float((mse / delta.var(0).clamp_min(1e-12)).mean())


def fit(model, train: TensorDict, args, seed: int):
    g = torch.Generator().manual_seed(seed)
    return fit_world_model(model, train, epochs=args.epochs, batch_size=args.batch_size, lr=args.lr,
                           lr_schedule=args.lr_schedule, tol=args.tol, weight_decay=args.weight_decay,
                           generator=g, progress=False)


def model_kwargs(system: System, width: str | None, encoder: str, min_logvar: float | None = None) -> dict:
    kwargs = dict(system.model)
    if min_logvar is not None:  # the model's floor of the normalised log-variance (class default -10)
        kwargs["min_logvar"] = min_logvar
    if width in (None, "own"):
        pass
    elif width == "default":
        kwargs.pop("hidden_sizes", None)
    else:
        kwargs["hidden_sizes"] = tuple(int(w) for w in width.split(","))
    return dict(kwargs, encoder=encoder)


def run(system: System, seed: int, args) -> list[dict]:
    """Per width and encoder: fit f^C; for ``gap`` also f^D on the true graph, for ``calibration``
    score each estimator's p from f^C (one f^C serves both)."""
    train, test = system.data(args.transitions, seed), system.data(args.test_transitions, 10_000 + seed)
    rows = []
    for width in args.widths:
        for encoder in args.encoders:
            kwargs = model_kwargs(system, width, encoder, args.min_logvar)
            fc_kwargs = dict(kwargs, members=args.members)
            torch.manual_seed(seed)
            f_c = CADYWorldModel(system.states, system.actions, structure=CausalStructure.full(**system.names),
                                 mask_mode="full", **fc_kwargs)
            fit_c = fit(f_c, train, args, seed)
            mse_c = normalised_mse(f_c, test)
            base = dict(system=system.name, seed=seed, width=str(tuple(f_c_hidden(f_c))), encoder=encoder)
            if args.part in ("gap", "both"):
                torch.manual_seed(seed)
                f_d = CADYWorldModel(system.states, system.actions, mask_mode="most_likely",
                                     structure=CausalStructure.from_adjacency(system.truth, **system.names), **kwargs)
                fit_d = fit(f_d, train, args, seed)
                mse_d = normalised_mse(f_d, test)
                rows.append(dict(base, part="gap", mse_fc=mse_c, mse_fd=mse_d, ratio=mse_d / mse_c,
                                 nll_fc=fit_c.train_losses[-1], nll_fd=fit_d.train_losses[-1],
                                 epochs=(fit_c.epochs, fit_d.epochs)))
                print(json.dumps(rows[-1]), flush=True)
            if args.part in ("calibration", "both"):
                rows.append(dict(base, part="ratios", null="noise", ratios=noise_ratios(f_c, train, seed).tolist(),
                                 truth=system.truth.tolist(), weak=list(system.weak)))
                for estimator in args.estimators:
                    g = torch.Generator().manual_seed(seed)
                    model = f_c
                    if estimator == "shadow":
                        model = shadow_fit(system, train, f_c, fc_kwargs, args, seed)
                        rows.append(dict(base, part="ratios", null="shadow", truth=system.truth.tolist(),
                                         ratios=noise_ratios(model, train, seed, args.shadow_copies).tolist(),
                                         weak=list(system.weak)))
                    p = estimate_causal_structure(model, train, estimator=estimator, generator=g)
                    rows.append(dict(base, part="calibration", estimator=estimator, mse_fc=mse_c,
                                     **score(p, system), probs=p.probs.tolist()))
                    print(json.dumps({k: v for k, v in rows[-1].items() if k != "probs"}), flush=True)
    return rows


def shadow_fit(system: System, train: TensorDict, f_c, kwargs: dict, args, seed: int):
    """f^C refitted with ``--shadow-copies`` shadow inputs (``with_shadow_inputs``) and the plain
    f^C's widths (the class default would widen it for the extra inputs), for ``estimator="shadow"``."""
    names = dict(state_names=system.states,
                 action_names=(*system.actions, *shadow_names(system.states, system.actions, args.shadow_copies)))
    shadowed = with_shadow_inputs(train, copies=args.shadow_copies, generator=torch.Generator().manual_seed(seed + 77))
    torch.manual_seed(seed)
    model = CADYWorldModel(**names, structure=CausalStructure.full(**names), mask_mode="full",
                           **dict(kwargs, hidden_sizes=tuple(f_c_hidden(f_c))))
    fit(model, shadowed, args, seed)
    return model


def run_agreement(system: System, seed: int, args) -> list[dict]:
    """``--refits`` f^C fits on one data set; magnitude and refit agreement of the attributions."""
    from torchrl_cady.causal import integrated_gradients

    train = system.data(args.transitions, seed)
    kwargs = model_kwargs(system, args.widths[0], args.encoders[0], args.min_logvar)
    per_sample = []
    for refit in range(args.refits):
        torch.manual_seed(1000 * seed + refit)
        f_c = CADYWorldModel(system.states, system.actions, structure=CausalStructure.full(**system.names),
                             mask_mode="full", **kwargs)
        fit(f_c, train, args, 1000 * seed + refit)
        x = f_c.inputs(train["observation"], train["action"])[:2000]
        per_sample.append(integrated_gradients(f_c.attributed_mean, x))  # [N, inputs, outputs]
    ig = torch.stack(per_sample)  # [refits, N, inputs, outputs]
    magnitude = ig.abs().mean(1).mean(0)
    centred = ig - ig.mean(1, keepdim=True)
    unit = centred / centred.norm(dim=1, keepdim=True).clamp_min(1e-12)
    corr = torch.einsum("anij,bnij->abij", unit, unit)
    pairs = ~torch.eye(args.refits, dtype=torch.bool)
    agreement = corr[pairs].mean(0)
    truth, identifiable = system.truth, identifiable_edges(system)
    row = dict(system=system.name, seed=seed, width=str(tuple(f_c_hidden(f_c))), part="agreement", refits=args.refits)
    for name, stat in (("magnitude", magnitude), ("agreement", agreement)):
        row.update({f"{name}_ident_min": float(stat[identifiable].min()), f"{name}_nonedge_max": float(stat[~truth].max()),
                    f"{name}_nonedge_median": float(stat[~truth].median())})
    print(json.dumps(row), flush=True)
    return [row]


def run_strength(system: System, seed: int, args) -> list[dict]:
    """Per true edge: the true dynamics' mean |IG| on ``system``'s data, in f^C's normalised units,
    and that over the strongest parent of the same output."""
    from torchrl_cady.causal import integrated_gradients

    if system.delta is None:
        raise ValueError(f"{system.name} has no known dynamics to measure edge strengths on")
    data = system.data(args.transitions, seed)
    obs, action = data["observation"], data["action"]
    n = obs.shape[-1]
    x = torch.cat([obs, action], -1)
    delta = system.delta(obs, action)
    error = float((obs + delta - data["next", "observation"]).abs().max())  # the data are these dynamics'
    inputs, outputs = Normalizer(x.shape[-1]), Normalizer(n)  # f^C's own statistics (fit_normalizers)
    inputs.fit(x)
    outputs.fit(delta)

    def normalised_delta(z):
        raw = inputs.denormalize(z)
        return outputs.normalize(system.delta(raw[:, :n], raw[:, n:]))

    attributions = integrated_gradients(normalised_delta, inputs.normalize(x)).abs().mean(0)
    relative = attributions / attributions.masked_fill(~system.truth, 0).amax(0).clamp_min(1e-12)
    identifiable = identifiable_edges(system)
    names = (*system.states, *system.actions)
    edges = [dict(edge=f"{names[i]} -> d {system.states[j]}", strength=float(attributions[i, j]),
                  relative=float(relative[i, j]),
                  kind="weak" if (i, j) in set(map(tuple, system.weak)) else "identifiable")
             for i, j in system.truth.nonzero().tolist()]
    row = dict(system=system.name, seed=seed, part="strength", edges=edges, dynamics_error=error,
               strength_ident_min=float(relative[identifiable].min()))
    print(json.dumps(dict(row, edges=len(edges))), flush=True)
    return [row]


def run_stopping(system: System, seed: int, args) -> list[dict]:
    """One from-scratch f^C fit of the whole epoch budget, one epoch at a time, with the held-out
    error after each; every stopping rule is then read off the same loss trajectory."""
    train, test = system.data(args.transitions, seed), system.data(args.test_transitions, 10_000 + seed)
    kwargs = model_kwargs(system, args.widths[0], args.encoders[0], args.min_logvar)
    torch.manual_seed(seed)
    f_c = CADYWorldModel(system.states, system.actions, structure=CausalStructure.full(**system.names),
                         mask_mode="full", **kwargs)
    g = torch.Generator().manual_seed(seed)
    losses, errors, optimizer = [], [], None
    for epoch in range(args.epochs):
        result = fit_world_model(f_c, train, epochs=1, batch_size=args.batch_size, lr=args.lr, tol=0.0,
                                 weight_decay=args.weight_decay, optimizer=optimizer, fit_normalizers=epoch == 0,
                                 generator=g, progress=False)
        optimizer = result.optimizer
        losses.append(result.train_losses[0])
        errors.append(normalised_mse(f_c, test))
    rows = []
    for patience in args.patience:
        stop = stop_epoch(losses, args.stop_tol, patience)
        rows.append(dict(system=system.name, seed=seed, part="stopping", patience=patience, epochs=stop,
                         mse_stop=errors[stop - 1], mse_full=errors[-1], mse_best=min(errors)))
        print(json.dumps(rows[-1]), flush=True)
    rows[-1].update(losses=losses, errors=errors)  # the trajectory, once per fit
    return rows


def stop_epoch(losses: list[float], tol: float, patience: int) -> int:
    """The number of epochs ``fit_world_model(tol=tol, patience=patience)`` runs on this trajectory."""
    calm = 0
    for epoch in range(1, len(losses)):
        calm = calm + 1 if abs(losses[epoch] - losses[epoch - 1]) < tol else 0
        if calm >= patience:
            return epoch + 1
    return len(losses)


def noise_ratios(f_c, train: TensorDict, seed: int, shadow_copies: int = 0) -> torch.Tensor:
    """The ``r`` a "does it exist" estimator maps to p, per edge (``attributions_and_null``'s
    ``A / null``): ``mean |IG|`` over f^C's predictive std (``noise_floor``), or, for an f^C fitted
    with ``shadow_copies`` shadow inputs, over the strongest shadow's attribution to the same
    output (``shadow``); recorded to choose their thresholds and slopes."""
    estimator = "shadow" if shadow_copies else "noise_floor"
    attributions, null, _ = attributions_and_null(f_c, train, estimator=estimator, max_samples=2000,
                                                  generator=torch.Generator().manual_seed(seed))
    return attributions / null


def identifiable_edges(system: System) -> torch.Tensor:
    """The true graph without its weak edges (those no estimator is asked to find)."""
    identifiable = system.truth.clone()
    for i, j in system.weak:
        identifiable[i, j] = False
    return identifiable


def score(p: CausalStructure, system: System) -> dict:
    truth, identifiable = system.truth, identifiable_edges(system)
    edges_or_non = ~(truth & ~identifiable)  # every entry except the weak edges
    return dict(nonedge_mean=float(p.probs[~truth].mean()), ident_min=float(p.probs[identifiable].min()),
                shd=p.shd(truth), weak=len(system.weak), auroc=p.auroc(truth),
                auroc_ident=p.auroc(truth, edges_or_non))


def f_c_hidden(model) -> list[int]:
    return [w.shape[-1] for w in model.weights[:-1]]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("part", choices=["gap", "calibration", "both", "stopping", "agreement", "strength"])
    parser.add_argument("--systems", nargs="+", default=[*SYSTEMS, *ENV_TASKS],
                        help="synthetic systems, registry tasks with a true graph, cartpole_box, or (stopping) a gymnasium id")
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--seed-offset", type=int, default=0)
    parser.add_argument("--transitions", type=int, default=2000)
    parser.add_argument("--test-transitions", type=int, default=1000)
    parser.add_argument("--epochs", type=int, default=64)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--lr", type=float, default=3e-3)
    parser.add_argument("--lr-schedule", default="cosine", choices=LR_SCHEDULES,
                        help="fit_world_model's lr_schedule for every fit but stopping's (one epoch at a time); "
                             "default: the library's; constant: the paper's")
    parser.add_argument("--tol", type=float, default=0.0, help="0: the full epoch budget for every fit")
    parser.add_argument("--weight-decay", type=float, default=0.0)
    parser.add_argument("--widths", nargs="+", default=["own"],
                        help="decoder widths '32,32', 'default' (the class default), 'own' (the system's: cartpole's preset, ...)")
    parser.add_argument("--encoders", nargs="+", default=["dense"], choices=["dense", "per_feature"])
    parser.add_argument("--estimators", nargs="+", default=["paper"])
    parser.add_argument("--min-logvar", type=float, default=None,
                        help="both models' floor of the normalised log-variance (default: the class's, -10)")
    parser.add_argument("--patience", nargs="+", type=int, default=[1, 2, 3, 5, 8, 64], help="stopping: rules compared")
    parser.add_argument("--stop-tol", type=float, default=1e-3, help="stopping: the tol of the rules compared")
    parser.add_argument("--refits", type=int, default=5, help="agreement: f^C fits per system and seed")
    parser.add_argument("--members", type=int, default=1, help="calibration: f^C's side-by-side members")
    parser.add_argument("--shadow-copies", type=int, default=3, help="calibration, estimator shadow: copies per variable")
    parser.add_argument("--json", default=None)
    parser.add_argument("--smoke", action="store_true", help="seconds: linear4, 1 seed, tiny data and budget")
    args = parser.parse_args()
    if args.smoke:
        args.systems, args.seeds, args.transitions, args.test_transitions, args.epochs = ["linear4"], 1, 200, 100, 2
    torch.set_num_threads(1)
    start = time.perf_counter()
    rows = []
    for name in args.systems:
        system = System(name)
        for seed in range(args.seed_offset, args.seed_offset + args.seeds):
            part = {"stopping": run_stopping, "agreement": run_agreement, "strength": run_strength}.get(args.part, run)
            rows += part(system, seed, args)
    seconds = time.perf_counter() - start
    print(f"{seconds:.0f} s in all")
    summarise(rows, args.part)
    if args.json:
        Path(args.json).write_text("\n".join(json.dumps(r) for r in rows) + "\n")

    def extreme(fn, part, key):
        values = [r[key] for r in rows if r["part"] == part]
        return fn(values) if values else None

    print(json.dumps({"part": args.part, "rows": len(rows), "gap_ratio_max": extreme(max, "gap", "ratio"),
                      "nonedge_p_max": extreme(max, "calibration", "nonedge_mean"),
                      "ident_p_min": extreme(min, "calibration", "ident_min"),
                      "agreement_ident_min": extreme(min, "agreement", "agreement_ident_min"),
                      "agreement_nonedge_max": extreme(max, "agreement", "agreement_nonedge_max"),
                      "strength_ident_min": extreme(min, "strength", "strength_ident_min"),
                      "strength_dynamics_error_max": extreme(max, "strength", "dynamics_error"),
                      "seconds": round(seconds, 1)}))


def summarise(rows: list[dict], part: str) -> None:
    if part in ("gap", "both"):
        summarise_gap([r for r in rows if r["part"] == "gap"])
    if part in ("calibration", "both"):
        summarise_calibration([r for r in rows if r["part"] == "calibration"])
        summarise_ratios([r for r in rows if r["part"] == "ratios"])
    if part == "stopping":
        summarise_stopping(rows)
    if part == "agreement":
        summarise_agreement(rows)
    if part == "strength":
        summarise_strength(rows)


def summarise_strength(rows: list[dict]) -> None:
    """Per system and true edge: its strength over its output's strongest parent (median and
    smallest over seeds), identifiable edges from the weakest up, then the weak ones."""
    print(f"\n{'system':>11} {'edge':>24} {'kind':>12} {'mean |IG|':>10} {'/ strongest parent (median, min)':>32}")
    for name in dict.fromkeys(r["system"] for r in rows):
        group = [r for r in rows if r["system"] == name]
        per_edge = {}
        for r in group:
            for e in r["edges"]:
                per_edge.setdefault((e["kind"] == "weak", e["edge"]), []).append(e)
        order = sorted(per_edge, key=lambda k: (k[0], statistics.median(e["relative"] for e in per_edge[k])))
        for key in order:
            es = per_edge[key]
            rel = [e["relative"] for e in es]
            print(f"{name:>11} {key[1]:>24} {es[0]['kind']:>12} {statistics.median(e['strength'] for e in es):>10.4f} "
                  f"{statistics.median(rel):>20.4f} {min(rel):>10.4f}")


def summarise_agreement(rows: list[dict]) -> None:
    print(f"\n{'system':>11} {'width':>10} {'seed':>4} {'statistic':>10} {'min ident. edge':>16} {'max non-edge':>13} {'median non-edge':>16}")
    for r in rows:
        for name in ("magnitude", "agreement"):
            print(f"{r['system']:>11} {r['width']:>10} {r['seed']:>4} {name:>10} {r[name + '_ident_min']:>16.4f} "
                  f"{r[name + '_nonedge_max']:>13.4f} {r[name + '_nonedge_median']:>16.4f}")


def summarise_stopping(rows: list[dict]) -> None:
    print(f"\n{'system':>11} {'patience':>8} {'epochs (per seed)':>18} {'nMSE at stop / after all epochs (per seed)':>44}")
    for key in sorted({(r["system"], r["patience"]) for r in rows}, key=str):
        group = [r for r in rows if (r["system"], r["patience"]) == key]
        ratios = ", ".join(f"{r['mse_stop'] / r['mse_full']:.2f}" for r in group)
        print(f"{key[0]:>11} {key[1]:>8} {str([r['epochs'] for r in group]):>18} {ratios:>44}")


def summarise_gap(rows: list[dict]) -> None:
    keys = ("system", "width", "encoder")
    print(f"\n{'system':>11} {'width':>12} {'encoder':>11} {'f^C nMSE':>10} {'f^D nMSE':>10} {'ratio':>6} (medians over seeds)")
    for key in sorted({tuple(r[k] for k in keys) for r in rows}, key=str):
        group = [r for r in rows if tuple(r[k] for k in keys) == key]
        med = {m: statistics.median(r[m] for r in group) for m in ("mse_fc", "mse_fd", "ratio")}
        print(f"{key[0]:>11} {key[1]:>12} {key[2]:>11} {med['mse_fc']:>10.2e} {med['mse_fd']:>10.2e} {med['ratio']:>6.2f}"
              f"  max ratio {max(r['ratio'] for r in group):.2f}")


def summarise_ratios(rows: list[dict]) -> None:
    """Where ``r`` (attribution over f^C's noise, or over the strongest shadow's) of the weakest
    identifiable edge and of the strongest non-edge lie, per system and seed: the room a
    threshold on r has."""
    print(f"\n{'system':>11} {'width':>12} {'seed':>4} {'null':>7} {'min r, identifiable edge':>24} {'max r, non-edge':>16} {'median r, non-edge':>18}")
    for r in rows:
        ratio, truth = torch.tensor(r["ratios"]), torch.tensor(r["truth"])
        ident = truth.clone()
        for i, j in r["weak"]:
            ident[i, j] = False
        print(f"{r['system']:>11} {r['width']:>12} {r['seed']:>4} {r.get('null', 'noise'):>7} {ratio[ident].min():>24.3f} {ratio[~truth].max():>16.3f} "
              f"{ratio[~truth].median():>18.3f}")


def summarise_calibration(rows: list[dict]) -> None:
    keys = ("system", "estimator", "width")
    print(f"\n{'system':>11} {'estimator':>12} {'width':>12} {'non-edge p':>10} {'min ident. p':>12} {'SHD':>5} {'weak':>4} {'AUROC':>6} (worst seed)")
    for key in sorted({tuple(r[k] for k in keys) for r in rows}, key=str):
        group = [r for r in rows if tuple(r[k] for k in keys) == key]
        print(f"{key[0]:>11} {key[1]:>12} {key[2]:>12} {max(r['nonedge_mean'] for r in group):>10.3f} "
              f"{min(r['ident_min'] for r in group):>12.3f} {max(r['shd'] for r in group):>5} {group[0]['weak']:>4} "
              f"{min(r['auroc_ident'] for r in group):>6.3f}")


if __name__ == "__main__":
    main()
