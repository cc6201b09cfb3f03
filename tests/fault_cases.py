"""The fault cases of the run folder, the recipe's config and the library's boundaries, on tiny
settings: each must end in a clear error or in a recovery (``tests/test_fault_cases.py`` runs
them, one test per case).

A case returns ``(result, detail)``. ``clear_error``: refused with a message that names the
culprit (a file, a key, a tensor, a PID); ``recovered``: the run or call goes on and gives what
the fault-free one gives; ``silent``: anything else (no error, or an unclear one); ``data_lost``:
results that were on disk are gone. ``smoke`` cases need no training run.
"""
from __future__ import annotations

import contextlib
import functools
import hashlib
import io
import json
import math
import multiprocessing
import os
import re
import shutil
import signal
import subprocess
import sys
import textwrap
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import torch

ROOT = Path(__file__).resolve().parents[1]
RECIPES = ROOT / "recipes"
sys.path.insert(0, str(RECIPES))
sys.path.insert(0, str(ROOT / "scripts"))

#: The tiny recipe settings of the cases (about a second per trial on an idle 2-core machine).
TINY = ["trials=2", "task.random_steps=60", "task.max_steps=25", "planner.population=40", "planner.horizon=5",
        "planner.iterations=2", "fit.epochs=2", "progress=false", "model.ig_samples=200", "model.ig_steps=8",
        "logger.backend=none"]


# --- fault injection (tests/test_run_folder.py uses these too) ---------------------------------
class Killed(BaseException):
    """Stands for the process dying at that point (not an Exception: nothing may catch it)."""


@contextlib.contextmanager
def die_at(target, name: str, call: int, *, after: bool = False, when: Callable = lambda *a, **k: True):
    """Within the block, the ``call``-th call of ``target.name`` (counting calls for which ``when``
    holds) raises :class:`Killed`, before it runs or, with ``after``, once it has."""
    original, count = getattr(target, name), [0]

    def wrapper(*args, **kwargs):
        hit = bool(when(*args, **kwargs))
        if hit:
            count[0] += 1
            if count[0] == call and not after:
                raise Killed(name)
        out = original(*args, **kwargs)
        if hit and count[0] == call and after:
            raise Killed(name)
        return out

    setattr(target, name, wrapper)
    try:
        yield
    finally:
        setattr(target, name, original)


class Payload:
    """Unpickling it creates ``marker``: the proof that loading ran code."""

    def __init__(self, marker) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return Path.touch, (Path(self.marker),)


def crafted(path, marker, *, new_format: bool) -> None:
    """A checkpoint that would create ``marker`` when unpickled: in the old format, or under a valid
    header and digest of the new one (only its payload is no longer tensors and plain data)."""
    buffer = io.BytesIO()
    torch.save({"trial": 0, "f_d": Payload(marker)}, buffer)
    data = buffer.getvalue()
    if new_format:
        data = f"TORCHRL_CADY_CHECKPOINT 1 sha256={hashlib.sha256(data).hexdigest()} bytes={len(data)}\n".encode() + data
    Path(path).write_bytes(data)


def flip_bit(path, offset_from_end: int = 100) -> None:
    data = bytearray(Path(path).read_bytes())
    data[-offset_from_end] ^= 0x10
    Path(path).write_bytes(bytes(data))


def old_format(path) -> None:
    """Rewrite a checkpoint in the format before this one (what runs before it left on disk)."""
    import numpy as np

    import run_folder as RF
    import utils_cady_mbrl as U

    state = RF.load_checkpoint(path)
    cfg = state["config"]
    buffer = U.make_replay_buffer(cfg["task"]["random_steps"] + cfg["trials"] * cfg["task"]["max_steps"])
    RF.restore_transitions(buffer, state["buffer"])
    old = {k: state[k] for k in ("trial", "rows", "wall_s", "optim", "logger")}
    for key in ("f_c", "f_d"):  # model settings were not saved then; the structure's names were
        old[key] = {k: v for k, v in state[key].items() if not k.endswith("_extra_state") or "structure" in k}
    n = state["rng"]["numpy"]
    old["rng"] = dict(state["rng"], numpy=(n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                                           n["cached_gaussian"]))
    old["buffer"] = buffer.state_dict()
    torch.save(old, path)


# --- the cases ---------------------------------------------------------------------------------
@dataclass
class Case:
    name: str
    group: int  # the numbered section below: 1 loading runs code ... 8 silent state changes
    expected: str
    run: Callable[["Workspace"], tuple[str, str]]
    smoke: bool
    kind: str  # the result it must give: clear_error or recovered


CASES: list[Case] = []


def case(name: str, group: int, expected: str, *, smoke: bool = False, recovers: bool = False):
    def register(fn):
        CASES.append(Case(name, group, expected, fn, smoke, "recovered" if recovers else "clear_error"))
        return fn

    return register


def refused(call: Callable, error, pattern: str, *, then: Callable[[], str | None] = lambda: None) -> tuple[str, str]:
    """``clear_error`` when ``call`` raises ``error`` with a message matching ``pattern`` and ``then``
    (a check afterwards, e.g. that nothing was written) finds nothing wrong."""
    try:
        call()
    except error as err:
        message = " ".join(f"{err} {err.__cause__ or ''}".split())  # Hydra's composition errors name the key in the cause
        if not re.search(pattern, message):
            return "silent", f"unclear {type(err).__name__}: {message[:100]}"
        problem = then()
        return ("silent", problem) if problem else ("clear_error", f"{type(err).__name__}: {message[:110]}")
    except Exception as err:  # noqa: BLE001 - the wrong kind of error is what this looks for
        return "silent", f"unexpected {type(err).__name__}: {str(err)[:100]}"
    return "silent", "no error"


class Workspace:
    """A scratch folder, the tiny configs and the uninterrupted reference run, built on demand."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.count = 0

    def folder(self, name: str) -> Path:
        self.count += 1
        return self.root / f"{self.count:02d}_{re.sub(r'[^A-Za-z0-9]+', '_', name)[:40]}"

    @staticmethod
    def config(run_dir, *overrides, name: str = "cartpole"):
        from hydra import compose, initialize_config_dir

        with initialize_config_dir(config_dir=str(RECIPES / "config"), version_base=None):
            return compose(config_name=name, overrides=[*TINY, f"run_dir={run_dir}", *overrides])

    @staticmethod
    def train(cfg) -> list[dict]:
        import cady_mbrl

        return scores(cady_mbrl.train(cfg)["rows"])

    @functools.cached_property
    def reference(self) -> list[dict]:
        return self.train(self.config(self.root / "reference"))

    @functools.cached_property
    def cut1(self) -> Path:
        """The reference run stopped after trial 1 (checkpoint.pt at 1, checkpoint.prev.pt at 0)."""
        run_dir = self.root / "cut1"
        self.train(self.config(run_dir, "stop_after_trial=1"))
        return run_dir

    def copy_of_cut1(self, name: str) -> Path:
        target = self.folder(name)
        shutil.copytree(self.cut1, target)
        return target

    def fake_run(self, name: str, *overrides) -> Path:
        """A folder holding a checkpoint of a run with ``overrides`` (written without training: the
        config comparison and the lock act before any model state is read)."""
        import run_folder as RF
        from omegaconf import OmegaConf

        run_dir = self.folder(name)
        with RF.RunFolder(run_dir) as folder:
            folder.open(OmegaConf.to_container(self.config(run_dir, *overrides), resolve=True), resume=False)
            folder.save({"trial": 0})
        return run_dir

    def recovered(self, run_dir: Path, rows: list[dict]) -> tuple[str, str]:
        on_disk = scores(json.loads((run_dir / "metrics.json").read_text()))
        if rows == self.reference and on_disk == self.reference:
            return "recovered", f"resumed; all {len(rows)} trials equal the uninterrupted run's"
        if len(on_disk) < len(self.reference):
            return "data_lost", f"{len(on_disk)} of {len(self.reference)} trials on disk"
        return "silent", "resumed, but the metrics differ from the uninterrupted run's"


def scores(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if not k.startswith("time/")} for r in rows]


# 1. loading a run folder runs code ------------------------------------------------------------
def _crafted_case(ws: Workspace, new_format: bool, load: Callable[[Path], object], error_name: str):
    import run_folder as RF

    run_dir = ws.folder("crafted")
    run_dir.mkdir(parents=True)
    marker = run_dir / "code_ran"
    crafted(run_dir / "checkpoint.pt", marker, new_format=new_format)
    error = getattr(RF, error_name) if isinstance(error_name, str) else error_name
    return refused(lambda: load(run_dir), error, re.escape(str(run_dir / "checkpoint.pt")),
                   then=lambda: "the payload ran: its marker file exists" if marker.exists() else None)


@case("crafted checkpoint.pt (old pickle format), resume=true", 1, "refused unexecuted, file and format named", smoke=True)
def crafted_old_resume(ws):
    return _crafted_case(ws, False, lambda d: ws.train(ws.config(d, "resume=true")), "OldFormatCheckpointError")


@case("crafted pickle under a valid header and digest, resume=true", 1, "refused unexecuted, file named", smoke=True)
def crafted_new_resume(ws):
    return _crafted_case(ws, True, lambda d: ws.train(ws.config(d, "resume=true")), "UnsafeCheckpointError")


@case("crafted checkpoint through the robustness cells' reload", 1, "refused unexecuted, file named", smoke=True)
def crafted_robustness(ws):
    import utils_robustness as R

    return _crafted_case(ws, True, lambda d: R.load_trained(d, torch.device("cpu")), "UnsafeCheckpointError")


@case("crafted checkpoint given to the converter script", 1, "refused unexecuted", smoke=True)
def crafted_converter(ws):
    import convert_checkpoint

    run_dir = ws.folder("crafted converter")
    run_dir.mkdir(parents=True)
    marker = run_dir / "code_ran"
    crafted(run_dir / "checkpoint.pt", marker, new_format=False)
    return refused(lambda: convert_checkpoint.convert(run_dir / "checkpoint.pt"), SystemExit, "refused without running",
                   then=lambda: "the payload ran" if marker.exists() else None)


@case("crafted checkpoint.pt in a sweep run folder (automatic resume)", 1, "refused unexecuted, file named")
def crafted_sweep(ws):
    import sweep
    from omegaconf import OmegaConf

    import run_folder as RF

    def resume(run_dir):
        config = OmegaConf.to_container(ws.config(run_dir), resolve=True)
        sweep.execute_run(config, "faults")

    return _crafted_case(ws, True, resume, RF.UnsafeCheckpointError)


# 2. resume never compares settings ------------------------------------------------------------
def _resume_refused(ws, name, pattern, *overrides):
    import run_folder as RF

    run_dir = ws.fake_run(name)
    before = (run_dir / "config.yaml").read_text() if (run_dir / "config.yaml").exists() else None
    return refused(lambda: ws.train(ws.config(run_dir, "resume=true", *overrides)), RF.RunFolderError, pattern,
                   then=lambda: "config.yaml was rewritten" if (run_dir / "config.yaml").exists() and
                   (run_dir / "config.yaml").read_text() != before else None)


@case("resume=true seed=7 on a seed-0 run", 2, "refused naming seed; nothing written", smoke=True)
def resume_seed(ws):
    return _resume_refused(ws, "seed", r"seed: 0 in the checkpoint -> 7 now", "seed=7")


@case("resume=true with fit.epochs and planner.population changed", 2, "refused naming both keys", smoke=True)
def resume_epochs_population(ws):
    return _resume_refused(ws, "epochs", r"fit\.epochs: 2 in the checkpoint -> 5 now; planner\.population: 40 in the "
                           r"checkpoint -> 60 now", "fit.epochs=5", "planner.population=60")


@case("resume=true with fewer trials", 2, "refused: trials may only grow", smoke=True)
def resume_fewer_trials(ws):
    return _resume_refused(ws, "fewer trials", r"trials: 2 in the checkpoint -> 1 now \(trials may only grow", "trials=1")


@case("a new run (resume=false, seed=1) in a folder holding a run", 4, "refused: pass resume=true or another run_dir", smoke=True)
def new_run_in_used_folder(ws):
    import run_folder as RF

    run_dir = ws.fake_run("new run")
    return refused(lambda: ws.train(ws.config(run_dir, "seed=1")), RF.RunFolderError,
                   re.escape(str(run_dir)) + r" already holds a run .* pass resume=true")


@case("robustness training on a folder holding a run with other settings", 2, "refused naming the key", smoke=True)
def robustness_other_settings(ws):
    import run_folder as RF
    import utils_robustness as R

    run_dir = ws.fake_run("robustness", "seed=3")
    overrides = [o for o in TINY if not o.startswith(("progress", "logger"))]
    return refused(lambda: R.train_with_recipe("cartpole", overrides, run_dir, torch.device("cpu")), RF.RunFolderError,
                   r"seed: 3 in the checkpoint -> 0 now")


@case("resume=true changing logger.backend, progress and threads only", 2, "resumes; equals the uninterrupted run", recovers=True)
def resume_free_keys(ws):
    run_dir = ws.copy_of_cut1("free keys")
    return ws.recovered(run_dir, ws.train(ws.config(run_dir, "resume=true", "logger.backend=csv", "progress=false",
                                                     "threads=1")))


# 3. more trials on resume ---------------------------------------------------------------------
@case("trials=1 run, then resume=true trials=2", 3, "resumes, replay buffer grown; equals trials=2 run", recovers=True)
def resume_more_trials(ws):
    run_dir = ws.folder("more trials")
    ws.train(ws.config(run_dir, "trials=1"))
    return ws.recovered(run_dir, ws.train(ws.config(run_dir, "resume=true", "trials=2")))


@case("a 60 + 1 x 25 replay buffer restored for 60 + 2 x 25, then filled", 3, "grows; every transition kept",
      smoke=True, recovers=True)
def buffer_grows(ws):
    from tensordict import TensorDict

    import run_folder as RF
    import utils_cady_mbrl as U

    def transitions(start, n):
        return TensorDict({"observation": torch.arange(start, start + n, dtype=torch.float32)[:, None]}, [n])

    small = U.make_replay_buffer(85)
    small.extend(transitions(0, 85))
    state = RF.load_checkpoint_bytes(RF.checkpoint_bytes({"buffer": RF.transitions_state(small)}))["buffer"]
    grown = U.make_replay_buffer(110)
    RF.restore_transitions(grown, state)
    grown.extend(transitions(85, 25))  # the trial the old capacity had no room for (IndexError before)
    ok = len(grown) == 110 and grown[:]["observation"].flatten().tolist() == list(range(110))
    return ("recovered", "110 transitions in order, none lost") if ok else ("silent", f"{len(grown)} transitions")


# 4. two runs in one folder --------------------------------------------------------------------
def _hold(run_dir, ready):
    import run_folder as RF

    RF.RunFolder(run_dir).__enter__()
    ready.send(os.getpid())
    time.sleep(600)


def start_holder(run_dir):
    """A forked process that holds ``run_dir``'s lock, and its PID once it holds it."""
    context = multiprocessing.get_context("fork")
    ready, child = context.Pipe()
    holder = context.Process(target=_hold, args=(run_dir, child), daemon=True)
    holder.start()
    return holder, ready.recv()


@case("a second run while another process holds the folder", 4, "refused naming folder and PID", smoke=True)
def second_run(ws):
    import run_folder as RF

    run_dir = ws.folder("second run")
    holder, pid = start_holder(run_dir)
    try:
        return refused(lambda: ws.train(ws.config(run_dir)), RF.RunFolderBusyError,
                       re.escape(f"run folder {run_dir} is in use by another run: PID {pid}"),
                       then=lambda: "config.yaml was written" if (run_dir / "config.yaml").exists() else None)
    finally:
        os.kill(holder.pid, signal.SIGKILL)
        holder.join()


@case("the lock file of a process killed with SIGKILL", 4, "taken over by the next run", smoke=True, recovers=True)
def stale_lock(ws):
    import run_folder as RF

    run_dir = ws.folder("stale lock")
    holder, pid = start_holder(run_dir)
    os.kill(pid, signal.SIGKILL)
    holder.join()
    with RF.RunFolder(run_dir) as folder:
        taken = (folder.stale_lock or {}).get("pid") == pid
    return ("recovered", f"stale lock of dead PID {pid} taken over") if taken else ("silent", "lock not taken over")


def _writer(path, seed, rounds, errors, text):
    import run_folder as RF

    for i in range(rounds):
        try:
            if text:
                RF.atomic_write_text(json.dumps({"writer": seed, "i": i, "rows": list(range(3000))}), path)
                json.loads(Path(path).read_text())
            else:
                RF.save_checkpoint({"writer": seed, "i": i, "w": torch.full((3000,), float(seed))}, path)
                RF.load_checkpoint(path)
        except Exception as err:  # noqa: BLE001 - counted
            errors.put(f"{type(err).__name__}: {err}")


def _two_writers(ws, text: bool, rounds: int = 150):
    path = ws.folder("two writers") / ("metrics.json" if text else "checkpoint.pt")
    path.parent.mkdir(parents=True)
    context = multiprocessing.get_context("fork")
    errors = context.Queue()
    procs = [context.Process(target=_writer, args=(path, seed, rounds, errors, text)) for seed in (1, 2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(300)
    found = []
    while not errors.empty():
        found.append(errors.get())
    leftovers = list(path.parent.glob("*.tmp"))
    if found or leftovers or any(p.exitcode for p in procs):
        return "silent", f"{len(found)} errors ({found[:1]}), {len(leftovers)} temporary files left"
    return "recovered", f"{2 * rounds} writes and reads by 2 processes: no error, no torn file"


@case("two processes saving one checkpoint path (save + load, 300 times)", 4, "no FileNotFoundError, no torn read", smoke=True, recovers=True)
def two_checkpoint_writers(ws):
    return _two_writers(ws, text=False)


@case("two processes writing one metrics file (300 times)", 4, "no FileNotFoundError, no torn read", smoke=True, recovers=True)
def two_text_writers(ws):
    return _two_writers(ws, text=True)


# 5. integrity ---------------------------------------------------------------------------------
def _damaged(ws, damage: Callable[[Path], None]):
    import run_folder as RF

    path = ws.folder("damaged") / "checkpoint.pt"
    path.parent.mkdir(parents=True)
    RF.save_checkpoint({"obs": torch.full((200,), 0.0044)}, path)
    damage(path)
    return refused(lambda: RF.load_checkpoint(path), RF.DamagedCheckpointError, re.escape(str(path)) + " is damaged")


@case("one flipped bit in a tensor payload", 5, "refused naming the file", smoke=True)
def flipped_bit(ws):
    return _damaged(ws, flip_bit)


@case("a checkpoint cut off (truncated) at the end", 5, "refused naming the file", smoke=True)
def truncated(ws):
    return _damaged(ws, lambda p: p.write_bytes(p.read_bytes()[:-50]))


@case("a checkpoint cut off inside its header", 5, "refused naming the file", smoke=True)
def truncated_header(ws):
    return _damaged(ws, lambda p: p.write_bytes(p.read_bytes()[:30]))


@case("both checkpoint.pt and checkpoint.prev.pt damaged, resume=true", 5, "refused naming both files", smoke=True)
def both_damaged(ws):
    import run_folder as RF

    run_dir = ws.fake_run("both damaged")
    with RF.RunFolder(run_dir) as folder:
        folder.config = RF.load_checkpoint(run_dir / "checkpoint.pt")["config"]
        folder.save({"trial": 1})  # now checkpoint.prev.pt exists too
    flip_bit(run_dir / "checkpoint.pt", 10)
    flip_bit(run_dir / "checkpoint.prev.pt", 10)
    return refused(lambda: ws.train(ws.config(run_dir, "resume=true")), RF.DamagedCheckpointError,
                   r"no usable checkpoint .*checkpoint\.pt is damaged.*checkpoint\.prev\.pt is damaged")


def _fallback(ws, name, damage):
    run_dir = ws.copy_of_cut1(name)
    damage(run_dir / "checkpoint.pt")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rows = ws.train(ws.config(run_dir, "resume=true"))
    named = any(str(run_dir / "checkpoint.pt") in str(w.message) and "prev" in str(w.message) for w in caught)
    kind, detail = ws.recovered(run_dir, rows)
    return (kind, "warned naming the file; from checkpoint.prev.pt: " + detail) if named else ("silent", "no warning")


@case("resume=true with a flipped bit in checkpoint.pt", 5, "warns naming it; resumes from checkpoint.prev.pt", recovers=True)
def fallback_flipped(ws):
    return _fallback(ws, "fallback flipped", flip_bit)


@case("resume=true with checkpoint.pt truncated", 5, "warns naming it; resumes from checkpoint.prev.pt", recovers=True)
def fallback_truncated(ws):
    return _fallback(ws, "fallback truncated", lambda p: p.write_bytes(p.read_bytes()[:1000]))


@case("resume=true on a checkpoint of the old format", 5, "refused: format named, converter command given")
def old_checkpoint(ws):
    import run_folder as RF

    run_dir = ws.copy_of_cut1("old format")
    old_format(run_dir / "checkpoint.pt")
    (run_dir / "checkpoint.prev.pt").unlink()
    return refused(lambda: ws.train(ws.config(run_dir, "resume=true")), RF.OldFormatCheckpointError,
                   r"old format .* python scripts/convert_checkpoint\.py")


@case("the converter on an old checkpoint, then resume=true", 5, "converted; resume equals the uninterrupted run", recovers=True)
def converted_checkpoint(ws):
    import convert_checkpoint

    run_dir = ws.copy_of_cut1("converted")
    old_format(run_dir / "checkpoint.pt")
    (run_dir / "checkpoint.prev.pt").unlink()
    convert_checkpoint.main([str(run_dir)])
    return ws.recovered(run_dir, ws.train(ws.config(run_dir, "resume=true")))


# kills at several points of a trial (the already-solid behaviour, kept) ----------------------
def _kill(ws, name, injection):
    run_dir = ws.copy_of_cut1(name)
    try:
        with injection():
            ws.train(ws.config(run_dir, "resume=true"))
        return "silent", "the injected kill did not happen"
    except Killed:
        pass
    kind, detail = ws.recovered(run_dir, ws.train(ws.config(run_dir, "resume=true")))
    return (kind, detail) if not list(run_dir.glob(".*.tmp")) else ("silent", "temporary files left")


def _is_checkpoint(path, *args, **kwargs):
    return Path(path).name == "checkpoint.pt"


def _kill_points():
    import cady_mbrl

    import checkpoint_file
    import run_folder as RF
    import utils_cady_mbrl as U

    return {
        "in the fit": lambda: die_at(cady_mbrl, "fit_cady", 1),
        "after collecting the episode": lambda: die_at(U, "collect_episode", 1, after=True),
        "after its metrics, before its checkpoint": lambda: die_at(U, "write_metrics", 1, after=True),
        "mid checkpoint write (temporary file written)": lambda: die_at(checkpoint_file, "_write_temp", 1, after=True,
                                                                  when=_is_checkpoint),
        "between keeping the previous checkpoint and the rename": lambda: die_at(
            RF.os, "replace", 1, when=lambda src, dst, **kw: Path(dst).name == "checkpoint.pt"),
    }


for _point in ("in the fit", "after collecting the episode", "after its metrics, before its checkpoint",
               "mid checkpoint write (temporary file written)", "between keeping the previous checkpoint and the rename"):
    case(f"killed {_point} (trial 2), resume=true", 5, "resume equals the uninterrupted run", recovers=True)(
        lambda ws, point=_point: _kill(ws, point, _kill_points()[point]))


SIGKILL_DRIVER = textwrap.dedent("""
    import os, runpy, signal, sys
    from pathlib import Path
    sys.path.insert(0, {recipes!r})
    import checkpoint_file
    write = checkpoint_file._write_temp
    def write_then_die(path, data):
        tmp = write(path, data)
        if Path(path).name == "checkpoint.pt":
            os.kill(os.getpid(), signal.SIGKILL)
        return tmp
    checkpoint_file._write_temp = write_then_die
    sys.argv = ["cady_mbrl.py", *{overrides!r}]
    runpy.run_path({recipes!r} + "/cady_mbrl.py", run_name="__main__")
""")


def sigkill_mid_checkpoint(run_dir: Path, *overrides: str) -> subprocess.CompletedProcess:
    """Run the recipe's command line in a subprocess that kills itself with SIGKILL as soon as its
    first checkpoint is written under its temporary name."""
    script = SIGKILL_DRIVER.format(recipes=str(RECIPES), overrides=[*TINY, f"run_dir={run_dir}", *overrides])
    return subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=600)


@case("SIGKILL of the recipe process mid checkpoint write, resume=true", 5, "stale lock taken over; equals uninterrupted", recovers=True)
def real_sigkill(ws):
    run_dir = ws.copy_of_cut1("sigkill")
    done = sigkill_mid_checkpoint(run_dir, "resume=true")
    if done.returncode != -signal.SIGKILL:
        return "silent", f"the process was not killed (exit {done.returncode})"
    return ws.recovered(run_dir, ws.train(ws.config(run_dir, "resume=true")))


# 6. NaN ---------------------------------------------------------------------------------------
@functools.cache
def _models():
    from torchrl_cady import CADYWorldModel, CausalStructure

    names = dict(state_names=["x", "x_dot", "theta", "theta_dot"], action_names=["force"])
    g = torch.Generator().manual_seed(0)
    obs, act = torch.randn(64, 4, generator=g), torch.rand(64, 1, generator=g) * 2 - 1
    f_d = CADYWorldModel.from_preset("cartpole", *names.values())
    f_c = CADYWorldModel.from_preset("cartpole", *names.values(), structure=CausalStructure.full(**names))
    for m in (f_d, f_c):
        m.fit_normalizers(obs, act, obs + 0.02 * act)
    return f_d, f_c, obs, act


def _planner(kind: str = "cem", **kwargs):
    from torchrl.data import Bounded

    from torchrl_cady.envs.cartpole import cartpole_reward
    from torchrl_cady.planners import CEMPlanner, MPPIPlanner

    cls = CEMPlanner if kind == "cem" else MPPIPlanner
    return cls(_models()[0], cartpole_reward, None, Bounded(-1.0, 1.0, shape=(1,)), population=20, horizon=3,
               iterations=2, **kwargs)


@case("NaN observation into CEMPlanner", 6, "ValueError naming the observation", smoke=True)
def nan_obs_cem(ws):
    return refused(lambda: _planner().plan(torch.tensor([0.0, math.nan, 0.0, 0.0])), ValueError, "^observation contains")


@case("inf in the warm-start plan into MPPIPlanner", 6, "ValueError naming the plan", smoke=True)
def inf_plan_mppi(ws):
    plan = torch.zeros(3, 1)
    plan[1] = math.inf
    return refused(lambda: _planner("mppi").plan(torch.zeros(4), plan), ValueError, "^plan 'mppi_plan' contains")


@case("CEMPlanner(min_std=nan)", 6, "ValueError at construction naming min_std", smoke=True)
def nan_min_std(ws):
    return refused(lambda: _planner(min_std=math.nan), ValueError, "^min_std must be")


@case("CEMPlanner(elite_ratio=nan)", 6, "ValueError naming elite_ratio", smoke=True)
def nan_elite_ratio(ws):
    return refused(lambda: _planner(elite_ratio=math.nan), ValueError, "^elite_ratio must be")


@case("recipe planner.min_std=nan", 6, "config error naming the key, before anything is written", smoke=True)
def recipe_nan_min_std(ws):
    return _config_refused(ws, "planner.min_std=nan", "planner.min_std")


@case("predict on rows holding a NaN", 6, "ValueError naming the observation", smoke=True)
def nan_predict(ws):
    obs = torch.zeros(5, 4)
    obs[3, 2] = math.nan
    return refused(lambda: _models()[0].predict(obs, torch.zeros(5, 1)), ValueError, "^observation contains 1")


@case("estimate_causal_structure, one NaN row, max_samples < N, 8 subsample seeds", 6, "ValueError every time", smoke=True)
def nan_estimate(ws):
    from torchrl_cady import estimate_causal_structure

    _, f_c, obs, act = _models()
    obs = obs.clone()
    obs[17, 1] = math.nan
    for seed in range(8):
        kind, detail = refused(lambda: estimate_causal_structure(f_c, obs, act, steps=2, max_samples=10,
                                                                 generator=torch.Generator().manual_seed(seed)),
                               ValueError, "^observation contains 1")
        if kind != "clear_error":
            return kind, f"seed {seed}: {detail}"
    return kind, detail + " (all 8 seeds)"


@case("an imagined trajectory that diverges to inf", 6, "ranked last, no error, no check in the rollout", smoke=True, recovers=True)
def diverging_rollout(ws):
    from torch import nn
    from torchrl.data import Bounded

    from torchrl_cady.planners import CEMPlanner

    class Explodes(nn.Module):  # any push to the right diverges
        def predict(self, obs, action, mask=None):
            nxt = torch.where(action > 0, torch.full_like(obs, math.inf), obs + action)
            return nxt, nxt, torch.zeros_like(obs)

    torch.manual_seed(0)
    planner = CEMPlanner(Explodes(), lambda o, a, n: -(n - 0.5).abs().sum(-1), None, Bounded(-1.0, 1.0, shape=(1,)),
                         population=50, horizon=2, iterations=3)
    action, _ = planner.plan(torch.zeros(1))
    ok = bool(torch.isfinite(action).all()) and action.item() <= 0
    return ("recovered", f"planned action {action.item():.2f} (the diverging half ranked last)") if ok else (
        "silent", f"action {action.item()}")


# 7. unclear or late errors --------------------------------------------------------------------
@case("float64 observations into predict", 7, "cast; equals the float32 call", smoke=True, recovers=True)
def float64_predict(ws):
    f_d, _, obs, act = _models()
    torch.manual_seed(0)
    single = f_d.predict(obs, act)[1]
    torch.manual_seed(0)
    double = f_d.predict(obs.double(), act.double())[1]
    same = torch.equal(single, double)
    return ("recovered", "float64 cast to the model's float32; equal") if same else ("silent", "differs")


@case("float64 transitions into estimate_causal_structure", 7, "cast; equals the float32 estimate", smoke=True, recovers=True)
def float64_estimate(ws):
    from torchrl_cady import estimate_causal_structure

    _, f_c, obs, act = _models()
    single = estimate_causal_structure(f_c, obs, act, steps=4).probs
    double = estimate_causal_structure(f_c, obs.double(), act.double(), steps=4).probs
    ok = torch.allclose(single, double)
    return ("recovered", "cast; same edge probabilities") if ok else ("silent", "differs")


@case("float64 observation into CEMPlanner", 7, "cast; a finite action in bounds", smoke=True, recovers=True)
def float64_planner(ws):
    action, plan = _planner().plan(torch.zeros(4, dtype=torch.float64))
    ok = action.dtype == torch.float32 and bool(action.abs().le(1).all()) and bool(torch.isfinite(plan).all())
    return ("recovered", "cast; action in bounds") if ok else ("silent", str(action))


@case("next_obs of the wrong width into the fit", 7, "ValueError naming the next observation", smoke=True)
def wrong_width(ws):
    from tensordict import TensorDict

    from torchrl_cady import CADYWorldModel, fit_world_model

    data = TensorDict({"observation": torch.zeros(8, 4), "action": torch.zeros(8, 1),
                       ("next", "observation"): torch.zeros(8, 3)}, [8])
    return refused(lambda: fit_world_model(CADYWorldModel(4, 1), data, progress=False), ValueError,
                   "^next observation must have the observation's shape")


@case("estimate_causal_structure on zero samples", 7, "ValueError: no transitions", smoke=True)
def zero_samples(ws):
    from torchrl_cady import estimate_causal_structure

    return refused(lambda: estimate_causal_structure(_models()[1], torch.zeros(0, 4), torch.zeros(0, 1)), ValueError,
                   "^no transitions to attribute")


def _config_refused(ws, override: str, key: str):
    """Refused naming ``key``, by Hydra while composing (a wrong type) or by the recipe's check."""
    import config_schema
    from hydra.errors import ConfigCompositionException

    run_dir = ws.folder(override)
    return refused(lambda: ws.train(ws.config(run_dir, override)), (config_schema.ConfigError, ConfigCompositionException),
                   re.escape(f"(nothing was written): {key}: ") + rf"|full_key: {re.escape(key)}\b",
                   then=lambda: f"{run_dir} was created" if run_dir.exists() else None)


for _override, _key in [("trials=-1", "trials"), ("planner.population=0", "planner.population"), ("seed=abc", "seed"),
                        ("seed=true", "seed"), ("seed=-1", "seed"), ("task.max_steps=0", "task.max_steps"),
                        ("task.random_steps=0", "task.random_steps"), ("collect_chunk=0", "collect_chunk")]:
    case(f"recipe {_override}", 7, f"config error naming {_key}; nothing written", smoke=True)(
        lambda ws, o=_override, k=_key: _config_refused(ws, o, k))


# 8. silent state changes ----------------------------------------------------------------------
def _settings_refused(key: str, **change):
    from torchrl_cady import CADYWorldModel

    state = CADYWorldModel.from_preset("cartpole", 4, 1).state_dict()
    return refused(lambda: CADYWorldModel.from_preset("cartpole", 4, 1, **change).load_state_dict(state), ValueError,
                   f"other settings .*{key}: ")


@case("a silu model's state dict into a relu model", 8, "refused naming activation", smoke=True)
def activation(ws):
    return _settings_refused("activation", activation="relu")


@case("a state dict with other encoder inputs", 8, "refused naming encoder_inputs", smoke=True)
def encoder_inputs(ws):
    return _settings_refused("encoder_inputs", encoder_inputs=["s0", "s2", "a0"])


@case("a state dict with other log-variance bounds", 8, "refused naming min_logvar", smoke=True)
def bounds(ws):
    return _settings_refused("min_logvar", min_logvar=-5.0)


@case("a name shared by a state and an action", 8, "refused naming it", smoke=True)
def shared_name(ws):
    from torchrl_cady import CausalStructure

    return refused(lambda: CausalStructure.uniform(state_names=["x", "v"], action_names=["v"]), ValueError, r"\['v'\] name both")


@case("set_probs with a structure over other variables", 8, "refused naming both variable lists", smoke=True)
def set_probs_names(ws):
    from torchrl_cady import CausalStructure

    s = CausalStructure.uniform(state_names=["x", "v"], action_names=["u"])
    return refused(lambda: s.set_probs(CausalStructure.full(state_names=["v", "x"], action_names=["u"])), ValueError,
                   r"\('v', 'x', 'u'\) are not this structure's \('x', 'v', 'u'\)")


@case("a never-fitted model predicts (3 calls)", 8, "UnfittedModelWarning, once", smoke=True)
def unfitted(ws):
    from torchrl_cady import CADYWorldModel
    from torchrl_cady.world_models import UnfittedModelWarning

    model = CADYWorldModel.from_preset("cartpole", 4, 1)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for _ in range(3):
            model.predict(torch.zeros(2, 4), torch.zeros(2, 1))
    found = [w for w in caught if issubclass(w.category, UnfittedModelWarning)]
    if len(found) == 1 and "never fitted" in str(found[0].message):
        return "clear_error", f"UnfittedModelWarning once in 3 calls: {str(found[0].message)[:70]}"
    return "silent", f"{len(found)} warnings"
