"""Planner speed on CADY models: our CEM / MPPI against torchrl's CEMPlanner, Cartpole and Pusher.

Setting: ``CADYWorldModel.from_preset("cartpole", ..., mask_mode="sample")`` (the paper's mode,
which draws a mask per imagined step: the costlier one; the default ``expected`` draws none) with
normalisers fitted on random cartpole transitions; population 500, horizon 15, 5 iterations, 1
particle; one CPU thread.
Reported: the median wall and CPU time of one planner call (one action) after warm-up. Our
planners call the model's ``rollout`` (CADY's fused feature-major step); torchrl's planner drives
the same model, through its
``predict``, in :class:`~torchrl_cady.envs.model_env.ModelEnv` (under ``torch.no_grad``, as ours
runs without autograd), with ``top_k`` = our elite count. The batch row
plans 32 envs in one call and reports time per env.

Pusher: ``CADYWorldModel.from_preset("pusher", ...)`` on Pusher-v5's 20 dynamic entries (the
goal passes through, as in the recipe), normalisers fitted on random transitions; population 500,
horizon 25, 5 iterations, 1 particle, mask mode ``sample``; our CEMPlanner beside torchrl's on
the same model, and the arithmetic floor of one call: its matrix-product FLOPs (population x
horizon x iterations model steps) at this CPU's single-thread sgemm rate, measured here, and that
floor plus the decoders' hidden activations (SiLU: an exponential each) at this CPU's measured
cost per element, ``pusher_activation_floor_ms``: what one call's arithmetic costs at the kernels'
own rates. Both scale with the host, so ``pusher_ours_cpu_ms`` over them compares hosts.

Batched envs: ``--envs 1,32,1000`` plans that many cartpole envs in one call (one plan each) and
reports, per batch size, the wall ms of a call and the actions per second each env gets
(``1000 / ms``) and all envs together.

``--device cuda`` runs our planners and models on that device (moved with ``.to(device)``; the
timings are wall time around calls that end in ``torch.cuda.synchronize()``): the Cartpole table,
the batched-envs table and our Pusher row; torchrl's planner and the sgemm floor are CPU figures
and run only with ``--device cpu`` (the default).

Run:  python benchmarks/planning.py   (about a minute). The last line is one JSON object:
``ours_cem_ms``, ``torchrl_cem_ms``, ``speedup`` (wall), ``ours_mppi_ms``, ``batch32_ms_per_env``,
``ours_cem_cpu_ms``, ``pusher_ours_cpu_ms``, ``pusher_torchrl_cpu_ms``, ``pusher_speedup`` (CPU),
``pusher_floor_ms``, ``pusher_activation_floor_ms``, ``pusher_particles_cpu_ms`` (one member, 5
particles), ``pusher_members_cpu_ms`` (5 members under ``member_propagation="tsinf"``, 5 particles,
``particle_reduction="max"``) and their ratio ``pusher_members_ratio``, ``device`` and ``batched_envs``
(``{B: {"ms_per_call", "actions_per_s_per_env", "actions_per_s"}}``); with another device the torchrl and floor keys are absent and
``pusher_ours_ms`` is wall time. ``--smoke`` (CI) runs the same code at population 50, horizon 4,
2 iterations, batches 1 and 4, in seconds.
"""
from __future__ import annotations

import argparse
import json
import statistics
import time

import torch
from tensordict import TensorDict

import torchrl_cady.envs  # noqa: F401  (registers the gymnasium id)
from torchrl_cady.envs import (
    CARTPOLE_ACTION_NAMES,
    CARTPOLE_ENV_ID,
    CARTPOLE_STATE_NAMES,
    cartpole_reward,
    cartpole_termination,
)
from torchrl_cady.envs import get_task
from torchrl_cady.envs.model_env import ModelEnv
from torchrl_cady.planners import CEMPlanner, MPPIPlanner
from torchrl_cady.world_models import CADYWorldModel


def interleaved_ms(calls: dict, repeats: dict, rounds: int, device: torch.device | None = None) -> tuple[dict, dict]:
    """Median wall and CPU (this thread) ms per call of each entry, timed in alternating rounds
    so that a change of machine load hits every planner alike. On a shared machine the CPU time
    is the steadier number: it leaves out the time this process waited for a core. On a CUDA
    ``device`` each call ends in a synchronisation, so the wall time holds the device's work."""
    sync = torch.cuda.synchronize if device is not None and device.type == "cuda" else (lambda: None)
    wall, cpu = {name: [] for name in calls}, {name: [] for name in calls}
    for _ in range(rounds):
        for name, call in calls.items():
            for _ in range(repeats[name]):
                sync()
                start, start_cpu = time.perf_counter(), time.thread_time()
                call()
                sync()
                wall[name].append(time.perf_counter() - start)
                cpu[name].append(time.thread_time() - start_cpu)
    median = lambda d: {name: 1e3 * statistics.median(values) for name, values in d.items()}  # noqa: E731
    return median(wall), median(cpu)


def warm_started(planner, td: TensorDict):
    """One call per action, feeding each call's shifted plan to the next, as in a rollout."""

    def call():
        out = planner(td.clone(False))
        td.set(planner.plan_key, out.get(("next", planner.plan_key)))

    return call


def _batch_sizes(text: str) -> list[int]:
    sizes = [int(v) for v in text.split(",") if v.strip()]
    if not sizes or min(sizes) < 1:
        raise argparse.ArgumentTypeError(f"--envs takes positive batch sizes like 1,32,1000, got {text!r}")
    return sizes


def main() -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=20, help="timed calls of each of our planners")
    parser.add_argument("--torchrl-repeats", type=int, default=5, help="timed calls of torchrl's planner (= rounds)")
    parser.add_argument("--envs", type=_batch_sizes, default=[32],
                        help="batch sizes of the batched-envs table: envs planned in one call, e.g. 1,32,1000")
    parser.add_argument("--device", default="cpu", help="device of our planners and models (cpu, cuda, cuda:1, ...)")
    parser.add_argument("--smoke", action="store_true", help="CI check: tiny sizes, one round, seconds")
    args = parser.parse_args()
    device = torch.device(args.device)
    on_cpu = device.type == "cpu"
    if args.smoke:
        args.repeats, args.torchrl_repeats, args.envs = 1, 1, sorted({1, 4, *(b for b in args.envs if b <= 32)})
    settings = dict(population=50, horizon=4, iterations=2, particles=1) if args.smoke else \
        dict(population=500, horizon=15, iterations=5, particles=1)

    # --- seeding and threads ------------------------------------------------------------------
    torch.manual_seed(0)
    torch.set_num_threads(1)

    from torchrl.envs import GymEnv
    from torchrl.modules import CEMPlanner as TorchRLCEMPlanner

    real = GymEnv(CARTPOLE_ENV_ID)
    real.set_seed(0)
    with torch.no_grad():
        data = real.rollout(200 if args.smoke else 1000, break_when_any_done=False)  # random actions, auto-reset
    model = CADYWorldModel.from_preset("cartpole", CARTPOLE_STATE_NAMES, CARTPOLE_ACTION_NAMES, mask_mode="sample")
    model.fit_normalizers(data["observation"], data["action"], data["next", "observation"])
    model.eval().to(device)

    fns = (cartpole_reward, cartpole_termination, real.action_spec)
    cem = CEMPlanner(model, *fns, elite_ratio=0.1, **settings)  # the planners follow the model's device
    mppi = MPPIPlanner(model, *fns, **settings)
    start = real.reset().select("observation").to(device)
    calls = {"ours_cem": warm_started(cem, start.clone()), "ours_mppi": warm_started(mppi, start.clone())}
    if on_cpu:  # torchrl's planner runs the model through ModelEnv, on the real env's (CPU) specs
        imagined = ModelEnv(model, real, cartpole_reward, cartpole_termination)
        theirs = TorchRLCEMPlanner(
            imagined, planning_horizon=settings["horizon"], optim_steps=settings["iterations"],
            num_candidates=settings["population"], top_k=cem.num_elites,
        )

        def torchrl_call():
            with torch.no_grad():  # as a collector runs its policy
                theirs(start.clone())

        calls["torchrl_cem"] = torchrl_call
    for envs in args.envs:  # one plan per env, all planned in one call
        batched = TensorDict(observation=start["observation"].expand(envs, -1).clone().uniform_(-0.05, 0.05),
                             batch_size=[envs])
        calls[f"envs{envs}"] = warm_started(cem, batched)
    for call in calls.values():  # warm-up (also builds the model env's pool of initial states)
        call()
    rounds = args.torchrl_repeats
    per_round = {name: 1 for name in calls}
    per_round["ours_cem"] = per_round["ours_mppi"] = max(1, args.repeats // rounds)
    timed, cpu = interleaved_ms(calls, per_round, rounds, device)
    with torch.inference_mode():
        states, reps = settings["population"], 2 if args.smoke else 200
        obs, action = torch.zeros(states, 4, device=device), torch.zeros(states, 1, device=device)
        noise, out = torch.randn(states, 4, device=device), torch.empty(states, 4, device=device)
        mask = model.structure.sample((states,)).to(device)
        step = model.rollout_step("sample")
        step_ms = interleaved_ms({"predict": lambda: model.predict(obs, action, mask),
                                  "step": lambda: step(obs, action, mask, noise, out)},
                                 {"predict": reps, "step": reps}, 3, device)[1 if on_cpu else 0]

    batched_envs = {
        envs: {"ms_per_call": round(timed[f"envs{envs}"], 3),
               "actions_per_s_per_env": round(1e3 / timed[f"envs{envs}"], 1),
               "actions_per_s": round(envs * 1e3 / timed[f"envs{envs}"], 1)}
        for envs in args.envs
    }
    result = {"ours_cem_ms": round(timed["ours_cem"], 3)}
    rows = [("ours CEMPlanner", "B=1", timed["ours_cem"], cpu["ours_cem"])]
    if on_cpu:
        result.update(torchrl_cem_ms=round(timed["torchrl_cem"], 3),
                      speedup=round(timed["torchrl_cem"] / timed["ours_cem"], 2))
        rows.append(("torchrl CEMPlanner via ModelEnv", "B=1", timed["torchrl_cem"], cpu["torchrl_cem"]))
    result["ours_mppi_ms"] = round(timed["ours_mppi"], 3)
    rows.append(("ours MPPIPlanner", "B=1", timed["ours_mppi"], cpu["ours_mppi"]))
    for envs in args.envs:
        if envs > 1:
            per_env = (timed[f"envs{envs}"] / envs, cpu[f"envs{envs}"] / envs)
            rows.append(("ours CEMPlanner", f"B={envs}, per env", *per_env))
    if 32 in args.envs:
        result["batch32_ms_per_env"] = round(timed["envs32"] / 32, 3)
    if on_cpu:
        result["ours_cem_cpu_ms"] = round(cpu["ours_cem"], 3)
    print(f"CADY cartpole preset ({model.num_parameters()} parameters), population {settings['population']}, "
          f"horizon {settings['horizon']}, {settings['iterations']} iterations, 1 particle, "
          f"{torch.get_num_threads()} thread, device {device}")
    print(f"{'planner':34s} {'batch':16s} {'median ms / action':>20s} {'(CPU ms)':>10s}")
    for name, batch, value, value_cpu in rows:
        print(f"{name:34s} {batch:16s} {value:20.2f} {value_cpu if on_cpu else float('nan'):10.2f}")
    model_calls = settings["horizon"] * settings["iterations"]
    if on_cpu:
        print(f"speedup of ours over torchrl's CEM: {result['speedup']:.1f}x wall, "
              f"{cpu['torchrl_cem'] / cpu['ours_cem']:.1f}x CPU.", end=" ")
    print(f"One model step on {states} states: predict {1e3 * step_ms['predict']:.0f} us, the fused "
          f"rollout_step our planners use {1e3 * step_ms['step']:.0f} us, so the {model_calls} sequential "
          f"model calls take {model_calls * step_ms['step']:.1f} ms of ours")
    print("\nBatched envs: CEM on the cartpole model, all envs planned in one call (wall time)")
    print(f"{'envs':>8s} {'ms / call':>12s} {'actions / s per env':>20s} {'actions / s, all envs':>22s}")
    for envs, row in batched_envs.items():
        print(f"{envs:8d} {row['ms_per_call']:12.2f} {row['actions_per_s_per_env']:20.1f} {row['actions_per_s']:22.1f}")
    result["batched_envs"] = {str(envs): row for envs, row in batched_envs.items()}
    result["device"] = str(device)
    result.update(pusher(args.smoke, rounds=args.torchrl_repeats, repeats=max(1, args.repeats // 10), device=device))
    print(json.dumps(result))
    return result


def sgemm_gflops() -> float:
    """This CPU's single-thread float32 matrix-product rate (best of 3, 1024 x 1024)."""
    a = torch.randn(1024, 1024)
    best = min(_cpu_seconds(lambda: a @ a) for _ in range(3))
    return 2 * 1024**3 / best / 1e9


def activation_ns(name: str, size: int) -> float:
    """This CPU's single-thread cost of the activation ``name``, ns per element, on ``size``
    fresh values (one imagined step's hidden activations; best of 5 passes of 20)."""
    from torchrl_cady.world_models.common import ACTIVATIONS

    act = ACTIVATIONS[name](inplace=True)
    source, work = torch.randn(size) * 2, torch.empty(size)
    copy = min(_cpu_seconds(lambda: [work.copy_(source) for _ in range(20)]) for _ in range(5))
    both = min(_cpu_seconds(lambda: [act(work.copy_(source)) for _ in range(20)]) for _ in range(5))
    return max(both - copy, 0.0) / 20 / size * 1e9


def _cpu_seconds(call) -> float:
    start = time.thread_time()
    call()
    return time.thread_time() - start


PARTICLES = 5  # the members' comparison: particles per candidate, and f^D's members


def pusher(smoke: bool, rounds: int, repeats: int, device: torch.device = torch.device("cpu")) -> dict:
    """Our CEMPlanner and torchrl's on the Pusher model, CPU ms per action, and the floor (on
    another device: ours only, wall ms)."""
    from torchrl.modules import CEMPlanner as TorchRLCEMPlanner

    on_cpu = device.type == "cpu"
    task = get_task("pusher")
    env = task.make_env(seed=0)
    with torch.no_grad():
        data = env.rollout(100 if smoke else 500, break_when_any_done=False)
    model = task.wrap_model(CADYWorldModel.from_preset("pusher", task.state_names, task.action_names, mask_mode="sample"))
    model.fit_normalizers(data["observation"], data["action"], data["next", "observation"])
    model.eval().to(device)
    settings = dict(population=50, horizon=4, iterations=2) if smoke else dict(population=500, horizon=25, iterations=5)
    cem = CEMPlanner(model, task.reward_fn, task.termination_fn, env.action_spec, elite_ratio=0.1, particles=1,
                     **settings)
    start = env.reset().select("observation").to(device)
    calls = {"ours": warm_started(cem, start.clone())}
    if on_cpu:
        # Five f^D members under TS-infinity, five particles each bound to a member, scored by the best
        # (the optimistic planner of docs/recipes.md), beside one member with five particles:
        # each member rolls out its own rows, so the two should cost about the same.
        ensemble = task.wrap_model(CADYWorldModel.from_preset("pusher", task.state_names, task.action_names,
                                                              mask_mode="sample", members=PARTICLES,
                                                              member_propagation="tsinf"))
        ensemble.fit_normalizers(data["observation"], data["action"], data["next", "observation"])
        ensemble.eval()
        for name, world_model, reduction in (("one member", model, "mean"), ("members", ensemble, "max")):
            planner = CEMPlanner(world_model, task.reward_fn, task.termination_fn, env.action_spec, elite_ratio=0.1,
                                 particles=PARTICLES, particle_reduction=reduction, **settings)
            calls[name] = warm_started(planner, start.clone())
        theirs = TorchRLCEMPlanner(
            ModelEnv(model, env, task.reward_fn, task.termination_fn), planning_horizon=settings["horizon"],
            optim_steps=settings["iterations"], num_candidates=settings["population"], top_k=cem.num_elites,
        )

        def torchrl_call():
            with torch.no_grad():
                theirs(start.clone())

        calls["torchrl"] = torchrl_call
    for call in calls.values():
        call()
    wall, cpu = interleaved_ms(calls, {"ours": repeats, "torchrl": 1, "one member": 1, "members": 1}, rounds, device)
    inner = model.world_model
    print(f"\nCADY pusher preset ({model.num_parameters()} parameters, 20 outputs), "
          f"population {settings['population']}, horizon {settings['horizon']}, {settings['iterations']} iterations, "
          f"1 particle, mask mode {inner.mask_mode}, device {device}")
    if not on_cpu:
        print(f"{'planner':34s} {'wall ms / action':>20s}\n{'ours CEMPlanner':34s} {wall['ours']:20.1f}")
        return {"pusher_ours_ms": round(wall["ours"], 2)}
    macs = inner.encoder_index.numel() ** 2 + sum(w.shape[0] * w.shape[1] * w.shape[2] for w in inner.weights)
    steps = settings["population"] * settings["horizon"] * settings["iterations"]
    gflops = sgemm_gflops()
    floor = 2 * macs * steps / gflops / 1e6
    hidden = inner.state_dim * sum(inner.hidden_sizes)  # activations per model step and row
    ns = activation_ns(inner.activation_name, hidden * settings["population"])
    activations = hidden * steps * ns / 1e6
    print(f"{'planner':34s} {'CPU ms / action':>20s}")
    print(f"{'ours CEMPlanner':34s} {cpu['ours']:20.1f}")
    print(f"{'torchrl CEMPlanner via ModelEnv':34s} {cpu['torchrl']:20.1f}")
    print(f"{'arithmetic floor':34s} {floor:20.1f}   ({2 * macs * steps / 1e6:.0f} MFLOP of matrix products "
          f"at this CPU's {gflops:.0f} GFLOP/s single-thread sgemm)")
    print(f"{'  + the activations':34s} {floor + activations:20.1f}   ({hidden * steps / 1e6:.1f} M "
          f"{inner.activation_name} at {ns:.2f} ns each, measured here)")
    print(f"speedup of ours over torchrl's CEM: {cpu['torchrl'] / cpu['ours']:.1f}x CPU; ours over the floor with "
          f"activations: {cpu['ours'] / (floor + activations):.2f}x")
    ratio = cpu["members"] / cpu["one member"]
    print(f"\n{PARTICLES} particles per candidate, ours:\n{'planner':34s} {'CPU ms / action':>20s}")
    print(f"{'one member, mean of the particles':34s} {cpu['one member']:20.1f}")
    print(f"{f'{PARTICLES} members (tsinf), the best one':34s} {cpu['members']:20.1f}   ({ratio:.2f}x)")
    return {"pusher_ours_cpu_ms": round(cpu["ours"], 2), "pusher_torchrl_cpu_ms": round(cpu["torchrl"], 2),
            "pusher_speedup": round(cpu["torchrl"] / cpu["ours"], 2), "pusher_floor_ms": round(floor, 2),
            "pusher_activation_floor_ms": round(floor + activations, 2),
            "pusher_particles_cpu_ms": round(cpu["one member"], 2), "pusher_members_cpu_ms": round(cpu["members"], 2),
            "pusher_members_ratio": round(ratio, 3)}


if __name__ == "__main__":
    main()
