"""Parameters and inference cost of one prediction from one input: CADY vs PETS (the paper's Table).

    python benchmarks/compute.py            # counts only, a few seconds
    python benchmarks/compute.py --time     # also times predict on a [500, 20] batch, one thread
    python benchmarks/compute.py --smoke    # CI: the counts and the timing on a [50, 2] batch

Models: CADY from its presets (cartpole 3 x 3, pusher 3 x 13, diff_drive 2 x 20 reading theta, v,
omega) and PETS as the paper's 5 members x 3 hidden layers of 200 on all three robots.

Three counts per model, each for one input (batch of one):

- matrix products, measured: ``torch.utils.flop_counter.FlopCounterMode`` around the call. It
  sees only matrix products (mm, addmm, bmm, baddbmm, einsum), at 2 FLOPs per multiply-add, and
  not the bias of ``addmm``/``baddbmm``. Counted twice: ``matmul_flops_reference`` on the
  reference path (autograd on, as in training: CADY runs each decoder as its own product) and
  ``matmul_flops_fused`` on the inference path (no grad: CADY's decoders run as one
  block-diagonal product per layer, whose zero blocks the counter sees too). ``macs`` = the
  reference FLOPs / 2, checked exactly against the architecture; ``matmul_flops`` = the
  reference count.
- element-wise work, counted from the architecture with one rule for both models: one op per
  bias add, per activation (SiLU counts as one), per mask multiply, per random number drawn and
  per arithmetic op around them; six per soft-clamped log-variance (two softplus, four add/sub);
  normalisation = 2 per input (subtract, divide) and 4 per output (denormalise the delta: multiply
  and add; add the state; scale the std).
- ``paper_rule``: our reconstruction of the paper's counter (NeuralCompression's ``count_flops``:
  fvcore's one FLOP per multiply-add, with ``nn.Linear``'s bias unseen, plus one FLOP per output
  element of add/sub/mul/div/exp/softplus/...; activations such as SiLU and random draws other
  than ``uniform`` uncounted). See docs/compute.md for what it reproduces.

CADY's call is ``predict``; its element-wise count draws the mask as the paper's
``mask_mode="sample"`` does (the default ``"expected"`` draws none). PETS is counted twice: ``pets_ts1`` is the
``predict`` of TS1 propagation, one member per input; ``pets_all`` is the forward of all members
for the input (``member_forward`` plus input normalisation, no sampling), what mbrl-lib's ensemble
forward does. The last line printed is one JSON object: per robot (``cartpole``, ``pusher``,
``diff_drive``) and model (``cady``, ``pets_ts1``, ``pets_all``) ``params``, ``matmul_flops``,
``matmul_flops_reference``, ``matmul_flops_fused``, ``macs``, ``elementwise``, ``ops``,
``paper_rule``; with ``--time``, ``timing_ms_1thread`` (median ms per call) and ``timing_batch``.
"""
from __future__ import annotations

import argparse
import json
import time

import torch
from torch.utils.flop_counter import FlopCounterMode

from torchrl_cady.world_models import CADYWorldModel
from torchrl_cady.world_models.pets import PETSWorldModel

ROBOTS = {
    "cartpole": dict(cady="cartpole", states=["x", "x_dot", "theta", "theta_dot"], actions=["force"]),
    "pusher": dict(cady="pusher", states=[f"s{i}" for i in range(20)], actions=[f"a{i}" for i in range(7)]),
    "diff_drive": dict(cady="diff_drive", states=["x", "y", "theta"], actions=["v", "omega"]),
}
# The paper's Table (Computational Requirements); its Jackal row is our diff_drive.
PAPER = {
    "cartpole": dict(cady_flops=235, pets_flops=416_160, cady_params=230, pets_params=416_048),
    "pusher": dict(cady_flops=23_563, pets_flops=470_800, cady_params=23_756, pets_params=470_240),
    "diff_drive": dict(cady_flops=1_542, pets_flops=409_120, cady_params=1_638, pets_params=412_060),
}
PETS_ARCH = dict(ensemble_size=5, hidden_sizes=(200, 200, 200))


def matmul_flops(fn) -> int:
    with FlopCounterMode(display=False) as counter:
        fn()
    return int(counter.get_total_flops())


def layers_of_cady(model: CADYWorldModel) -> list[tuple[int, int, int, bool]]:
    """``(copies, fan_in, fan_out, activated)`` of every linear layer one input goes through."""
    if model.encoder_kind != "dense":
        raise ValueError("only the dense encoder is a matrix product; count per_feature by hand")
    d = model.encoder_index.numel()
    last = len(model.weights) - 1
    return [(1, d, d, False)] + [(w.shape[0], w.shape[1], w.shape[2], k < last) for k, w in enumerate(model.weights)]


def layers_of_pets(model: PETSWorldModel, members: int) -> list[tuple[int, int, int, bool]]:
    last = len(model.weights) - 1
    return [(members, w.shape[1], w.shape[2], k < last) for k, w in enumerate(model.weights)]


def network_costs(layers) -> tuple[int, int, int]:
    """``(multiply-adds, bias adds, activations)``."""
    macs = sum(c * i * o for c, i, o, _ in layers)
    bias = sum(c * o for c, _, o, _ in layers)
    act = sum(c * o for c, _, o, activated in layers if activated)
    return macs, bias, act


def cady_costs(model: CADYWorldModel) -> dict:
    n, p, d = model.state_dim, model.action_dim, model.encoder_index.numel()
    macs, bias, act = network_costs(layers_of_cady(model))
    obs, action = torch.zeros(1, n), torch.zeros(1, p)
    elementwise = {
        "bias": bias, "activation": act, "mask": d * n, "logvar_clamp": 6 * n,
        # Bernoulli edges: a uniform draw and a comparison for each of the (n + p) x n edges;
        # Gaussian sample: draw, std = exp(0.5 logvar) (2), loc + scale * noise (2).
        "sampling": 2 * (n + p) * n + 5 * n,
        "normalisation": 2 * (n + p) + 4 * n,
    }
    return _entry(model, macs, lambda: model.predict(obs, action), elementwise,
                  paper_rule=macs + 2 * d + d * n + 6 * n)


def pets_costs(model: PETSWorldModel, members: str) -> dict:
    n, p, e = model.state_dim, model.action_dim, model.ensemble_size
    obs, action = torch.zeros(1, n), torch.zeros(1, p)
    if members == "ts1":
        model.propagation = "ts1"
        macs, bias, act = network_costs(layers_of_pets(model, 1))
        call = lambda: model.predict(obs, action)  # noqa: E731
        # one draw picks the member; Gaussian sample as for CADY
        elementwise = {"bias": bias, "activation": act, "mask": 0, "logvar_clamp": 6 * n,
                       "sampling": 1 + 5 * n, "normalisation": 2 * (n + p) + 4 * n}
        paper_rule = macs + bias + 6 * n
    else:
        macs, bias, act = network_costs(layers_of_pets(model, e))
        call = lambda: model.member_forward(model.inputs(obs, action))  # noqa: E731
        elementwise = {"bias": bias, "activation": act, "mask": 0, "logvar_clamp": 6 * n * e,
                       "sampling": 0, "normalisation": 2 * (n + p)}
        paper_rule = macs + bias + 6 * n * e
    return _entry(model, macs, call, elementwise, paper_rule=paper_rule)


def _entry(model, macs: int, call, elementwise: dict, *, paper_rule: int) -> dict:
    # Autograd on selects the plain per-decoder products (the architecture as written, what
    # training runs); off, the block-diagonal inference path of CADYWorldModel.
    with torch.enable_grad():
        reference = matmul_flops(call)
    with torch.no_grad():
        fused = matmul_flops(call)
    if reference != 2 * macs:
        raise AssertionError(f"{type(model).__name__}: FlopCounterMode saw {reference} FLOPs on the reference path, "
                             f"the architecture has {macs} multiply-adds")
    total = sum(elementwise.values())
    return {"params": model.num_parameters(), "matmul_flops": reference, "matmul_flops_reference": reference,
            "matmul_flops_fused": fused, "macs": macs, "elementwise": elementwise,
            "elementwise_total": total, "ops": macs + total, "paper_rule": paper_rule}


def measure(robot: str) -> dict:
    spec = ROBOTS[robot]
    cady = CADYWorldModel.from_preset(spec["cady"], spec["states"], spec["actions"])
    pets = PETSWorldModel(len(spec["states"]), len(spec["actions"]), **PETS_ARCH)
    out = {"cady": cady_costs(cady), "pets_ts1": pets_costs(pets, "ts1"), "pets_all": pets_costs(pets, "all")}
    c, t, a = out["cady"], out["pets_ts1"], out["pets_all"]
    paper = PAPER[robot]
    out["paper"] = paper
    out["cady_over_pets"] = {
        "params": c["params"] / a["params"],
        "macs_ts1": c["macs"] / t["macs"], "macs_all": c["macs"] / a["macs"],
        "ops_ts1": c["ops"] / t["ops"], "ops_all": c["ops"] / a["ops"],
        "paper_flops": paper["cady_flops"] / paper["pets_flops"], "paper_params": paper["cady_params"] / paper["pets_params"],
    }
    return out


def time_predict(batch=(500, 20), reps: int = 20) -> dict:
    """Median milliseconds of one ``predict`` on a ``batch`` of inputs, one thread, no grad."""
    torch.set_num_threads(1)
    spec = ROBOTS["cartpole"]
    obs, action = torch.randn(*batch, 4), torch.rand(*batch, 1) * 2 - 1
    cady = CADYWorldModel.from_preset("cartpole", spec["states"], spec["actions"])
    pets = PETSWorldModel(4, 1, **PETS_ARCH)
    calls = {"cady": lambda: cady.predict(obs, action)}
    for propagation in ("ts1", "tsinf"):
        model = PETSWorldModel(4, 1, propagation=propagation, **PETS_ARCH)
        calls[f"pets_{propagation}"] = lambda m=model: m.predict(obs, action)
    calls["pets_all_members"] = lambda: pets.member_forward(pets.inputs(obs, action))
    result = {}
    with torch.no_grad():
        for name, call in calls.items():
            call()
            times = []
            for _ in range(reps):
                start = time.perf_counter()
                call()
                times.append(time.perf_counter() - start)
            result[name] = round(1e3 * sorted(times)[reps // 2], 3)
    return result


def print_table(results: dict) -> None:
    head = (f"{'robot':<11}{'model':<10}{'params':>10}{'paper':>10}{'mm FLOPs':>11}{'fused mm':>10}{'MACs':>10}{'elem.':>8}"
            f"{'MACs+elem':>11}{'paper rule':>12}{'paper FLOPs':>13}")
    print(head)
    print("-" * len(head))
    for robot, r in results.items():
        paper = r["paper"]
        rows = [("CADY", r["cady"], paper["cady_params"], paper["cady_flops"]),
                ("PETS TS1", r["pets_ts1"], paper["pets_params"], None),
                ("PETS all", r["pets_all"], paper["pets_params"], paper["pets_flops"])]
        for k, (name, c, p_params, p_flops) in enumerate(rows):
            print(f"{robot if k == 0 else '':<11}{name:<10}{c['params']:>10,}{p_params:>10,}{c['matmul_flops_reference']:>11,}"
                  f"{c['matmul_flops_fused']:>10,}{c['macs']:>10,}"
                  f"{c['elementwise_total']:>8,}{c['ops']:>11,}{c['paper_rule']:>12,}{'' if p_flops is None else f'{p_flops:,}':>13}")
        ratio = r["cady_over_pets"]
        print(f"{'':<11}PETS / CADY: params x{1 / ratio['params']:.0f} (paper x{1 / ratio['paper_params']:.0f}), "
              f"MACs TS1 x{1 / ratio['macs_ts1']:.0f}, all x{1 / ratio['macs_all']:.0f} (paper FLOPs x{1 / ratio['paper_flops']:.0f}), "
              f"MACs+elem TS1 x{1 / ratio['ops_ts1']:.0f}, all x{1 / ratio['ops_all']:.0f}")
    print()
    print("element-wise breakdown (bias / activation / mask / logvar clamp / sampling / normalisation):")
    for robot, r in results.items():
        for name in ("cady", "pets_ts1", "pets_all"):
            e = r[name]["elementwise"]
            print(f"  {robot:<11}{name:<9}" + " / ".join(f"{e[k]:,}" for k in ("bias", "activation", "mask", "logvar_clamp", "sampling", "normalisation")))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--time", action="store_true", help="also time predict on a [500, 20] batch, one thread")
    parser.add_argument("--smoke", action="store_true", help="CI check: the counts, and --time on a [50, 2] batch, 3 calls")
    args = parser.parse_args()
    torch.manual_seed(0)
    results = {robot: measure(robot) for robot in ROBOTS}
    print_table(results)
    if args.time or args.smoke:
        batch, reps = ((50, 2), 3) if args.smoke else ((500, 20), 20)
        timing = time_predict(batch, reps)
        print(f"\npredict, batch {batch[0]} x {batch[1]}, one thread, median ms: " + ", ".join(f"{k} {v}" for k, v in timing.items()))
        results["timing_ms_1thread"], results["timing_batch"] = timing, list(batch)
    print(json.dumps(results))


if __name__ == "__main__":
    main()
