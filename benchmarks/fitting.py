"""Fitting speed: milliseconds per training step of ``fit_world_model``, its Adam against torch's default.

One training step is what ``fit_world_model`` repeats: a minibatch of 8 (the paper's batch), the
Gaussian NLL, backward, an optimiser step. It is most of a recipe's time on the small models
(the Cartpole main job spends about as long fitting as planning and evaluating together:
docs/compute.md). Models: CADY with the Cartpole preset (230 parameters, ``mask_mode`` the
default ``expected``) and the Pusher preset (20 dynamic states, 7 actions), and PETS (S) on
Cartpole; random data, normalisers fitted. Each model is fitted with
:func:`~torchrl_cady.world_models.make_optimizer` (what ``fit_world_model`` creates: the fused
Adam kernel on CPU) and with ``torch.optim.Adam``'s default implementation, the peer, in the same
process, alternating, so the ratio holds on a loaded machine. One torch thread.

Run:  python benchmarks/fitting.py   (about half a minute). The last line is one JSON object:
per model (``cartpole_cady``, ``pusher_cady``, ``cartpole_pets_s``) ``fused_ms``, ``default_ms``
(median ms per step over the rounds) and ``speedup`` (default / fused); ``threads``. ``--smoke``
(CI) runs 2 rounds of 20 steps.
"""
from __future__ import annotations

import argparse
import json
import statistics
import time

import torch
from tensordict import TensorDict

from torchrl_cady.envs.cartpole import CARTPOLE_ACTION_NAMES, CARTPOLE_STATE_NAMES
from torchrl_cady.envs.pusher import PUSHER_ACTION_NAMES, PUSHER_DYNAMIC_STATE_NAMES
from torchrl_cady.world_models import CADYWorldModel, PETSWorldModel, fit_world_model, make_optimizer


def models() -> dict:
    return {
        "cartpole_cady": lambda: CADYWorldModel.from_preset("cartpole", CARTPOLE_STATE_NAMES, CARTPOLE_ACTION_NAMES),
        "pusher_cady": lambda: CADYWorldModel.from_preset("pusher", PUSHER_DYNAMIC_STATE_NAMES, PUSHER_ACTION_NAMES),
        "cartpole_pets_s": lambda: PETSWorldModel.from_preset("pets_s", len(CARTPOLE_STATE_NAMES), len(CARTPOLE_ACTION_NAMES)),
    }


def step_ms(model, data, optimizer, steps: int, batch_size: int = 8) -> float:
    """Wall ms per step of ``steps`` training steps (one epoch of ``steps * batch_size`` rows)."""
    rows = data[: steps * batch_size]
    start = time.perf_counter()
    fit_world_model(model, rows, epochs=1, batch_size=batch_size, tol=0.0, optimizer=optimizer,
                    fit_normalizers=False, progress=False, generator=torch.Generator().manual_seed(0))
    return (time.perf_counter() - start) / steps * 1e3


def main() -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=7, help="alternating timed rounds per optimiser")
    parser.add_argument("--steps", type=int, default=250, help="training steps per round")
    parser.add_argument("--smoke", action="store_true", help="CI check: 2 rounds of 20 steps, seconds")
    args = parser.parse_args()
    rounds, steps = (2, 20) if args.smoke else (args.rounds, args.steps)
    torch.set_num_threads(1)
    torch.manual_seed(0)
    result = {"threads": torch.get_num_threads()}
    print(f"{'model':<16} {'params':>7} {'fused Adam ms/step':>19} {'default Adam ms/step':>21} {'speedup':>8}")
    for name, build in models().items():
        model = build()
        n, p = model.state_dim, model.action_dim
        g = torch.Generator().manual_seed(1)
        obs, action = torch.randn(steps * 8, n, generator=g), torch.rand(steps * 8, p, generator=g) * 2 - 1
        data = TensorDict({"observation": obs, "action": action,
                           ("next", "observation"): obs + 0.1 * torch.tanh(obs.roll(1, -1)) + 0.05 * action.mean(-1, keepdim=True)},
                          [obs.shape[0]])
        model.fit_normalizers(obs, action, data["next", "observation"])
        optimizers = {"fused": make_optimizer(model, lr=3e-3), "default": torch.optim.Adam(model.parameters(), lr=3e-3)}
        assert optimizers["fused"].defaults["fused"], "make_optimizer did not pick the fused kernel on CPU"
        times = {k: [] for k in optimizers}
        step_ms(model, data, optimizers["default"], min(steps, 20))  # warm-up
        for _ in range(rounds):
            for k, opt in optimizers.items():
                times[k].append(step_ms(model, data, opt, steps))
        fused, default = statistics.median(times["fused"]), statistics.median(times["default"])
        result[name] = {"fused_ms": fused, "default_ms": default, "speedup": default / fused}
        print(f"{name:<16} {model.num_parameters():>7} {fused:>19.3f} {default:>21.3f} {default / fused:>7.2f}x")
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
