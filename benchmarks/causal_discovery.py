"""Causal discovery with the paper's two-phase procedure on random-policy data.

    python benchmarks/causal_discovery.py --env cartpole --seeds 3
    python benchmarks/causal_discovery.py --env diff_drive --seeds 3

Per seed: collect random-policy transitions, fit the fully wired contribution model f^C (the
task's architecture, the paper's training settings), estimate p from Integrated Gradients, and
score p against the env's ground-truth graph (``--patience 5 --lr-schedule cosine``: the
library's fit defaults instead of the paper's). f^C has ``--members`` independently initialised
copies fitted side by side (default 5; ``--members 1`` is the paper's single f^C), and p is
estimated from their mean prediction. Cartpole uses the paper's 5-3-3-3-2 decoders; the
wheeled robot reads all five inputs (x, y, theta, v, omega) through decoders 5-20-20-2, not the
position-dropping ``diff_drive`` preset, so that the graph search has the x and y rows to reject.
Prints p beside the truth, a table of scores, writes heatmap PNGs (into ``--out``), and ends with
one JSON line: ``env``, ``members``, ``auroc_median``, ``auroc_identifiable_min``, ``weak_edges_p``,
``shd_median``, ``seconds``. ``--smoke`` (CI): 1 seed, 200 transitions, 1 epoch, 2 members, heatmaps in
a fresh temporary folder unless ``--out`` is given.
"""
from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import torch
from torchrl.envs import GymEnv
from tqdm.auto import tqdm

from torchrl_cady.envs import cartpole, diff_drive
from torchrl_cady.causal import ESTIMATORS, CausalStructure, shadow_names
from torchrl_cady.procedure import fit_cady
from torchrl_cady.world_models import CADY_PRESETS, LR_SCHEDULES, CADYWorldModel

# model: keyword arguments of CADYWorldModel for f^C; weak: true edges too small to identify.
TASKS = {
    "cartpole": dict(
        env_id=cartpole.CARTPOLE_ENV_ID, model=CADY_PRESETS["cartpole"], states=cartpole.CARTPOLE_STATE_NAMES,
        actions=cartpole.CARTPOLE_ACTION_NAMES, truth=cartpole.cartpole_true_graph, weak=cartpole.CARTPOLE_WEAK_EDGES,
    ),
    "diff_drive": dict(
        env_id=diff_drive.DIFF_DRIVE_ENV_ID, model=dict(hidden_sizes=(20, 20)), states=diff_drive.DIFF_DRIVE_STATE_NAMES,
        actions=diff_drive.DIFF_DRIVE_ACTION_NAMES, truth=diff_drive.diff_drive_true_graph, weak=(),
    ),
}


def random_transitions(env_id: str, steps: int, seed: int):
    """``steps`` random-action transitions, the env reset whenever an episode ends."""
    env = GymEnv(env_id)
    env.set_seed(seed)
    torch.manual_seed(seed)
    return env.rollout(steps, break_when_any_done=False)


def run_seed(task: dict, seed: int, args) -> dict:
    data = random_transitions(task["env_id"], args.transitions, seed)
    actions = task["actions"]
    if args.estimator == "shadow":  # f^C reads shadow copies beside the real inputs (fit_cady draws them)
        actions = (*actions, *shadow_names(task["states"], actions))
    names = dict(state_names=task["states"], action_names=actions)
    torch.manual_seed(seed)
    f_c = CADYWorldModel(**names, structure=CausalStructure.full(**names), members=args.members, **task["model"])
    g = torch.Generator().manual_seed(seed)
    settings = dict(epochs=args.epochs, batch_size=args.batch_size, patience=args.patience, lr_schedule=args.lr_schedule)
    result = fit_cady(f_c, None, data, fit=settings, estimate=dict(estimator=args.estimator), generator=g)
    p, fit = result.structure, result.contribution
    truth = task["truth"]()
    identifiable = torch.ones_like(truth)
    for i, j in task["weak"]:
        identifiable[i, j] = False
    p.plot(Path(args.out) / f"{args.env}_seed{seed}.png", truth=truth, title=f"{args.env}, seed {seed}")
    return {
        "seed": seed, "structure": p, "epochs": fit.epochs,
        "auroc": p.auroc(truth), "auroc_identifiable": p.auroc(truth, identifiable),
        "weak_edges_p": [round(p.probs[i, j].item(), 4) for i, j in task["weak"]],
        "shd": p.shd(truth),
    }


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The command line (``argv``, default ``sys.argv``), with ``--smoke``'s sizes applied."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", choices=sorted(TASKS), default="cartpole")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--transitions", type=int, default=2000)
    parser.add_argument("--epochs", type=int, default=64, help="f^C's maximum epochs (the paper's 64)")
    parser.add_argument("--batch-size", type=int, default=8, help="the paper's 8")
    parser.add_argument("--members", type=int, default=5, help="copies of f^C fitted side by side (1: the paper's)")
    parser.add_argument("--patience", type=int, default=1,
                        help="epochs in a row with a loss change under 1e-3 that stop f^C's fit (1: the paper's rule)")
    parser.add_argument("--lr-schedule", default="constant", choices=LR_SCHEDULES,
                        help="f^C's learning rate over its fit (constant: the paper's; cosine: the library's default)")
    parser.add_argument("--estimator", choices=ESTIMATORS, default="paper", help="attributions -> p (default: the paper's)")
    parser.add_argument("--out", default=None, help="heatmap folder (default benchmarks/out)")
    parser.add_argument("--smoke", action="store_true", help="CI check: tiny sizes, seconds")
    args = parser.parse_args(argv)
    if args.smoke:
        args.seeds, args.transitions, args.epochs, args.members = 1, 200, 1, 2
    args.out = args.out or (tempfile.mkdtemp(prefix="causal_discovery_smoke_") if args.smoke else "benchmarks/out")
    return args


def main() -> None:
    args = parse_args()
    torch.set_num_threads(1)
    task = TASKS[args.env]
    start = time.perf_counter()
    rows = [run_seed(task, seed, args) for seed in tqdm(range(args.seeds), desc="seeds")]
    seconds = time.perf_counter() - start

    print(f"\nground truth ({args.env}), [input, output]:")
    print(CausalStructure.from_adjacency(task["truth"](), state_names=task["states"], action_names=task["actions"]))
    for row in rows:
        print(f"\nseed {row['seed']} learned p:\n{row['structure']}")
    print(f"\n{'seed':>4} {'AUROC':>7} {'AUROC(ident.)':>14} {'weak-edge p':>18} {'SHD':>4} {'epochs':>6}")
    for row in rows:
        print(f"{row['seed']:>4} {row['auroc']:>7.3f} {row['auroc_identifiable']:>14.3f} {str(row['weak_edges_p']):>18} {row['shd']:>4} {row['epochs']:>6}")
    print(f"heatmaps in {args.out}/; {seconds:.1f} s in all")
    print(json.dumps({
        "env": args.env,
        "members": args.members,
        "auroc_median": statistics.median(r["auroc"] for r in rows),
        "auroc_identifiable_min": min(r["auroc_identifiable"] for r in rows),
        "weak_edges_p": [r["weak_edges_p"] for r in rows],
        "shd_median": statistics.median(r["shd"] for r in rows),
        "seconds": round(seconds, 1),
    }))


if __name__ == "__main__":
    main()
