"""Run folders (recipes/run_folder.py) and the recipe's config check, under faults: kills at
several points of a trial, damaged and crafted checkpoints, two runs on one folder, changed
settings on resume, bad config values. Every case ends in a clear error or in a resume equal to
the uninterrupted run."""
import doctest
import json
import multiprocessing
import os
import re
import signal
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

ROOT = Path(__file__).resolve().parents[1]
RECIPES = ROOT / "recipes"
sys.path.insert(0, str(RECIPES))
sys.path.insert(0, str(ROOT / "scripts"))
import cady_mbrl  # noqa: E402
import config_schema  # noqa: E402
import convert_checkpoint  # noqa: E402
from fault_cases import TINY, Killed, crafted, die_at, flip_bit, old_format, start_holder  # noqa: E402
import run_folder as RF  # noqa: E402
import utils_cady_mbrl as U  # noqa: E402

def config(run_dir, *overrides):
    with initialize_config_dir(config_dir=str(RECIPES / "config"), version_base=None):
        return compose(config_name="cartpole", overrides=[*TINY, f"run_dir={run_dir}", *overrides])


def scores(rows):
    return [{k: v for k, v in r.items() if not k.startswith("time/")} for r in rows]


def metrics(run_dir):
    return scores(json.loads((Path(run_dir) / "metrics.json").read_text()))


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The uninterrupted tiny run (trials 0, 1, 2) that every recovered run must reproduce."""
    return scores(cady_mbrl.train(config(tmp_path_factory.mktemp("reference")))["rows"])


def test_docstring_examples():
    import checkpoint_file

    for module in (RF, checkpoint_file, config_schema):  # recipes/ is outside pytest's doctest paths
        assert doctest.testmod(module, optionflags=doctest.ELLIPSIS).failed == 0


# --- 1. loading a run folder never runs code ---------------------------------------------------
@pytest.mark.parametrize("new_format", [False, True])
def test_a_crafted_checkpoint_is_refused_without_running_it(tmp_path, new_format):
    import utils_robustness as R

    marker = tmp_path / "code_ran"
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    crafted(run_dir / "checkpoint.pt", marker, new_format=new_format)
    error = RF.UnsafeCheckpointError if new_format else RF.OldFormatCheckpointError
    with pytest.raises(error, match=str(run_dir / "checkpoint.pt")):
        cady_mbrl.train(config(run_dir, "resume=true"))
    with pytest.raises(error):
        R.load_trained(run_dir, torch.device("cpu"))  # the robustness cells' reload
    with pytest.raises((SystemExit, RF.CheckpointError)):
        convert_checkpoint.convert(run_dir / "checkpoint.pt")  # the converter does not run it either
    assert not marker.exists()


def test_no_code_here_unpickles_with_weights_only_false():
    import ast

    for path in [*RECIPES.glob("*.py"), *(ROOT / "benchmarks").glob("*.py"), *(ROOT / "scripts").glob("*.py"),
                 *(ROOT / "torchrl_cady").rglob("*.py")]:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Call) and getattr(node.func, "attr", None) == "load":
                for kw in node.keywords:
                    assert not (kw.arg == "weights_only" and getattr(kw.value, "value", True) is False), path


# --- 2. and 3. resume compares settings; trials may grow -----------------------------------
@pytest.fixture(scope="module")
def cut(tmp_path_factory):
    """A one-trial run stopped after trial 0 (tests that resume it work on a copy)."""
    run_dir = tmp_path_factory.mktemp("cut") / "run"
    cady_mbrl.train(config(run_dir, "trials=1", "stop_after_trial=0"))
    return run_dir


@pytest.fixture(scope="module")
def cut1(tmp_path_factory):
    """The reference run stopped after trial 1: checkpoint.pt at trial 1, checkpoint.prev.pt at trial 0."""
    run_dir = tmp_path_factory.mktemp("cut1") / "run"
    cady_mbrl.train(config(run_dir, "stop_after_trial=1"))
    return run_dir


def copy_of(run_dir, tmp_path):
    import shutil

    target = tmp_path / "run"
    shutil.copytree(run_dir, target)
    return target


def test_resume_refuses_other_settings_naming_each_and_writes_nothing(cut, tmp_path):
    run_dir = copy_of(cut, tmp_path)
    before = {p.name: p.read_bytes() for p in run_dir.iterdir() if p.is_file() and p.name != ".lock"}
    with pytest.raises(RF.RunFolderError, match=r"seed: 0 in the checkpoint -> 7 now"):
        cady_mbrl.train(config(run_dir, "resume=true", "trials=1", "seed=7"))
    with pytest.raises(RF.RunFolderError, match=r"fit.epochs: 2 in the checkpoint -> 3 now; planner.population: 40"):
        cady_mbrl.train(config(run_dir, "resume=true", "trials=1", "fit.epochs=3", "planner.population=50"))
    with pytest.raises(RF.RunFolderError, match=r"trials: 1 in the checkpoint -> 0 now \(trials may only grow"):
        cady_mbrl.train(config(run_dir, "resume=true", "trials=0"))
    with pytest.raises(RF.RunFolderError, match="already holds a run .* pass resume=true"):
        cady_mbrl.train(config(run_dir, "trials=1", "seed=1"))  # a second, new run in the same folder
    after = {p.name: p.read_bytes() for p in run_dir.iterdir() if p.is_file() and p.name != ".lock"}
    assert after == before  # config.yaml still says seed 0


def test_a_run_from_before_a_key_existed_resumes_with_the_value_it_ran_with(cut, tmp_path):
    """A checkpoint written before ``planner.propagation`` and ``model.contribution_hidden_sizes``
    existed resumes under today's config where that config keeps their old behaviour
    (``config_schema.keys_added_later``: the schema's defaults), and is refused, naming the key, where it does not."""
    for name, overrides in [("same", ()), ("other", ("planner.propagation=mean",))]:
        run_dir = copy_of(cut, tmp_path / name)
        state = RF.load_checkpoint(run_dir / "checkpoint.pt")
        del state["config"]["planner"]["propagation"], state["config"]["model"]["contribution_hidden_sizes"]
        del state["config"]["fit"]["dynamics_weight_decay"], state["config"]["fit"]["every_steps"]
        RF.save_checkpoint(state, run_dir / "checkpoint.pt")
        if not overrides:  # an absent fit.dynamics_weight_decay is f^C's decay (null), no longer the default
            rows = cady_mbrl.train(config(run_dir, "resume=true", "trials=1", "fit.dynamics_weight_decay=null"))["rows"]
            assert len(rows) == 2
        else:
            with pytest.raises(RF.RunFolderError,
                               match=re.escape("planner.propagation: 'sample' (absent) in the checkpoint -> 'mean' now")):
                cady_mbrl.train(config(run_dir, "resume=true", "trials=1", *overrides))


def test_resume_with_more_trials_grows_the_buffer_and_equals_uninterrupted(cut, tmp_path, reference):
    run_dir = copy_of(cut, tmp_path)
    # trials 1 -> 2, with settings that may change on resume changed too
    rows = cady_mbrl.train(config(run_dir, "resume=true", "trials=2", "logger.backend=csv", "threads=1"))["rows"]
    assert scores(rows) == reference  # the buffer held 60 + 1 x 25 transitions, it now takes 60 + 2 x 25
    assert RF.load_checkpoint(run_dir / "checkpoint.pt")["config"]["trials"] == 2


def test_the_keys_that_may_change_on_resume():
    saved = {"seed": 0, "trials": 2, "resume": False, "stop_after_trial": 0, "device": "cpu", "threads": 1,
             "logger": {"backend": "csv", "project": "p"}, "progress": True, "collect_chunk": 25, "run_dir": "a",
             "fit": {"epochs": 2, "lr": 0.003}, "planner": {"population": 40}}
    free = {**saved, "trials": 5, "resume": True, "stop_after_trial": None, "device": "cuda", "threads": 2,
            "logger": {"backend": "wandb", "project": "q"}, "progress": False, "collect_chunk": 7, "run_dir": "b"}
    assert RF.changed_settings(saved, free) == []
    assert RF.changed_settings(saved, {**saved, "fit": {"epochs": 2, "lr": 0.001}, "seed": True}) == [
        "fit.lr: 0.003 in the checkpoint -> 0.001 now", "seed: 0 in the checkpoint -> True now"]
    assert RF.changed_settings(saved, {**saved, "planner": {}}) == ["planner.population: 40 in the checkpoint -> '(absent)' now"]


# --- 4. one run per folder; unique temporary names -------------------------------------------
# Two processes writing one checkpoint or metrics path: the fault cases (tests/test_fault_cases.py),
# 300 writes and reads each.
def test_a_second_run_refuses_naming_folder_and_pid_and_a_dead_holder_is_taken_over(tmp_path):
    run_dir = tmp_path / "run"
    holder, pid = start_holder(run_dir)  # a forked process, without a second interpreter start-up
    try:
        assert pid == holder.pid
        with pytest.raises(RF.RunFolderBusyError, match=f"run folder {run_dir} is in use by another run: PID {holder.pid}"):
            cady_mbrl.train(config(run_dir))
        assert not (run_dir / "config.yaml").exists()
    finally:
        os.kill(holder.pid, signal.SIGKILL)
        holder.join()
    with RF.RunFolder(run_dir) as folder:  # the kernel dropped the dead holder's lock
        assert folder.stale_lock["pid"] == holder.pid
        with pytest.raises(RF.RunFolderBusyError, match=f"PID {os.getpid()}"):
            RF.RunFolder(run_dir).__enter__()  # the same process twice is refused too
    with RF.RunFolder(run_dir) as folder:
        assert folder.stale_lock is None  # a clean exit leaves no stale lock


# --- 5. integrity: a damaged checkpoint is named, and resume falls back -------------------------
@pytest.mark.parametrize("damage", ["flipped bit", "truncated", "header"])
def test_a_damaged_checkpoint_is_named(tmp_path, damage):
    path = tmp_path / "checkpoint.pt"
    RF.save_checkpoint({"obs": torch.full((100,), 0.0044)}, path)
    if damage == "flipped bit":
        flip_bit(path)
    elif damage == "truncated":
        path.write_bytes(path.read_bytes()[:-7])
    else:
        path.write_bytes(path.read_bytes()[:20])
    with pytest.raises(RF.DamagedCheckpointError, match=f"{path} is damaged"):
        RF.load_checkpoint(path)


def test_resume_falls_back_to_the_previous_checkpoint(cut1, tmp_path, reference):
    run_dir = copy_of(cut1, tmp_path)
    assert RF.load_checkpoint(run_dir / "checkpoint.prev.pt")["trial"] == 0
    flip_bit(run_dir / "checkpoint.pt")  # (a cut-off file takes the same path: fault_cases.py runs both)
    with pytest.warns(RuntimeWarning, match=f"{run_dir / 'checkpoint.pt'} is damaged.*resuming from .*prev.pt \\(trial 0\\)"):
        rows = cady_mbrl.train(config(run_dir, "resume=true"))["rows"]
    assert scores(rows) == reference and metrics(run_dir) == reference
    assert RF.load_checkpoint(run_dir / "checkpoint.prev.pt")["trial"] == 1  # the good ones are kept
    flip_bit(run_dir / "checkpoint.pt")
    flip_bit(run_dir / "checkpoint.prev.pt")
    with pytest.raises(RF.DamagedCheckpointError, match="no usable checkpoint .*checkpoint.pt is damaged.*prev.pt is damaged"):
        cady_mbrl.train(config(run_dir, "resume=true"))


def test_an_old_checkpoint_is_refused_with_the_command_that_converts_it(cut, tmp_path, reference):
    run_dir = copy_of(cut, tmp_path)
    old_format(run_dir / "checkpoint.pt")
    with pytest.raises(RF.OldFormatCheckpointError, match="old format .* python scripts/convert_checkpoint.py"):
        cady_mbrl.train(config(run_dir, "resume=true", "trials=1"))
    convert_checkpoint.main([str(run_dir)])
    assert (run_dir / "checkpoint.pt.old").exists()
    assert scores(cady_mbrl.train(config(run_dir, "resume=true", "trials=1"))["rows"]) == reference[:2]


# --- kills at several points of a trial --------------------------------------------------------
def is_checkpoint(path, *args, **kwargs):
    return Path(path).name == "checkpoint.pt"


#: Where a run (here resumed after trial 1) dies in trial 2, besides the real SIGKILL below;
#: fault_cases.py also kills it in the fit, after the collection and with the temporary file written.
KILL_POINTS = {
    "after its metrics, before its checkpoint": lambda: die_at(U, "write_metrics", 1, after=True),
    "between keeping the previous checkpoint and the rename": lambda: die_at(
        RF.os, "replace", 1, when=lambda src, dst, **kw: Path(dst).name == "checkpoint.pt"),
}


@pytest.mark.parametrize("point", list(KILL_POINTS))
def test_killed_at_several_points_of_a_trial_then_resumed_equals_uninterrupted(cut1, tmp_path, reference, point):
    run_dir = copy_of(cut1, tmp_path)
    with pytest.raises(Killed), KILL_POINTS[point]():
        cady_mbrl.train(config(run_dir, "resume=true"))
    assert scores(cady_mbrl.train(config(run_dir, "resume=true"))["rows"]) == reference
    assert metrics(run_dir) == reference and not list(run_dir.glob(".*.tmp"))


def _train_until_sigkill(cfg):
    import checkpoint_file  # where the checkpoint's atomic write lives

    write = checkpoint_file._write_temp

    def write_then_die(path, data):
        tmp = write(path, data)
        if Path(path).name == "checkpoint.pt":  # trial 2's checkpoint is on disk under its temporary name
            os.kill(os.getpid(), signal.SIGKILL)
        return tmp

    checkpoint_file._write_temp = write_then_die
    cady_mbrl.train(cfg)


def test_a_real_sigkill_mid_checkpoint_then_resume_equals_uninterrupted(cut1, tmp_path, reference):
    """A forked child (no second interpreter start-up) killed by the kernel; fault_cases.py does the
    same to the recipe's command line (``sigkill_mid_checkpoint``)."""
    run_dir = copy_of(cut1, tmp_path)
    child = multiprocessing.get_context("fork").Process(target=_train_until_sigkill, args=(config(run_dir, "resume=true"),))
    child.start()
    child.join(300)
    assert child.exitcode == -signal.SIGKILL
    assert list(run_dir.glob(".checkpoint.pt.*.tmp")) and RF.load_checkpoint(run_dir / "checkpoint.pt")["trial"] == 1
    assert json.loads((run_dir / ".lock").read_text())["pid"] != os.getpid()  # the dead run's, stale now
    assert scores(cady_mbrl.train(config(run_dir, "resume=true"))["rows"]) == reference
    assert not list(run_dir.glob(".*.tmp"))


# --- 7. the config is checked before anything is written (fault_cases.py: more keys)
@pytest.mark.parametrize("override, named", [
    ("fit.lr=nan", "fit.lr"), ("planner.elite_ratio=0.01", "planner.elite_ratio"), ("model.activation=gelu", "model"),
    ("planner.propagation=tsinf", "planner.propagation"), ("model.contribution_hidden_sizes=[16,0]", "model"),
    ("planner.exploration_weight=-1", "planner.exploration_weight"),
    ("planner.exploration_variables=[x,x]", "planner.exploration_variables"),
    ("fit.lr_schedule=step", "fit.lr_schedule"), ("+planner.foo=1", "planner.foo"),
])
def test_a_bad_config_value_is_named_before_anything_is_written(tmp_path, override, named):
    run_dir = tmp_path / "run"
    with pytest.raises(config_schema.ConfigError, match=re.escape(f"(nothing was written):\n  {named}: ")):
        cady_mbrl.train(config(run_dir, override))
    assert not run_dir.exists()


@pytest.mark.parametrize("override, named", [
    ("fit.epochs=2.0", "fit.epochs"), ("progress=maybe", "progress"), ("model.hidden_sizes=[2.5]", "model.hidden_sizes[0]"),
    ("planner.horizon=abc", "planner.horizon"), ("planner.foo=1", "planner.foo"),
])
def test_a_wrong_type_or_an_unknown_key_is_refused_while_composing(tmp_path, override, named):
    from hydra.errors import ConfigCompositionException

    with pytest.raises(ConfigCompositionException) as info:
        config(tmp_path / "run", override)
    assert f"full_key: {named}\n" in str(info.value.__cause__)


def test_the_command_line_refuses_before_hydra_creates_the_run_folder(tmp_path):
    """Hydra creates ``hydra.run.dir`` (the run folder) before the job starts: the recipe's Hydra
    callback (``config_schema.CheckConfig``) refuses first."""
    import subprocess

    run_dir = tmp_path / "run"
    done = subprocess.run([sys.executable, str(RECIPES / "cady_mbrl.py"), "planner.alpha=nan", f"run_dir={run_dir}"],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 1 and "planner.alpha: alpha must be a finite number" in done.stderr, done.stderr[-2000:]
    assert not run_dir.exists()


def test_every_problem_is_listed_at_once():
    with pytest.raises(config_schema.ConfigError) as info:
        cady_mbrl.train(config("/nonexistent/run", "seed=-1", "trials=-1", "planner.population=0"))
    assert [line.split(":")[0].strip() for line in str(info.value).splitlines()[1:]] == [
        "seed", "trials", "planner.population"]
