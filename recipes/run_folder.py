"""Run folders you can trust: safe checkpoints, one run per folder, resumes that check what they resume.

A run folder (``run_dir``) holds, besides what the recipe writes (metrics, plots, logs):

- ``checkpoint.pt``, the state after the last finished trial, and ``checkpoint.prev.pt``, the
  one before it, in the format of :mod:`checkpoint_file` (tensors and plain data behind a
  digest, loaded with ``weights_only=True``); a damaged one is named, and a resume falls back to
  ``checkpoint.prev.pt``.
- the run's resolved config, inside the checkpoint (the copy a resume compares against) and as
  ``config.yaml`` (for people).
- ``.lock``: the PID, host and start time of the run using the folder, under an advisory
  ``flock`` held for the life of the run. The kernel drops the lock when the process dies, so
  the lock file of a killed run is stale and the next run takes it over.

Every file is written atomically (:mod:`checkpoint_file`).
"""
from __future__ import annotations

import json
import os
import random
import socket
import tempfile
import time
import warnings
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch

from checkpoint_file import (  # noqa: F401  (re-exported: the run folder's API)
    FORMAT,
    MAGIC,
    CheckpointError,
    DamagedCheckpointError,
    OldFormatCheckpointError,
    UnsafeCheckpointError,
    _remove,
    _write_temp,
    atomic_write_bytes,
    atomic_write_text,
    checkpoint_bytes,
    load_checkpoint,
    load_checkpoint_bytes,
    save_checkpoint,
)

try:
    import fcntl
except ImportError:  # not POSIX: no lock (said in docs/reliability.md)
    fcntl = None

__all__ = [
    "CheckpointError", "DamagedCheckpointError", "OldFormatCheckpointError", "UnsafeCheckpointError",
    "RunFolderError", "RunFolderBusyError", "RunFolder", "RESUMABLE_KEYS", "atomic_write_bytes", "atomic_write_text",
    "checkpoint_bytes", "save_checkpoint", "load_checkpoint", "load_checkpoint_bytes", "changed_settings", "rng_state", "set_rng_state", "transitions_state",
    "restore_transitions",
]

CHECKPOINT, PREVIOUS, LOCK = "checkpoint.pt", "checkpoint.prev.pt", ".lock"
#: Settings a resume may change: they steer how the run goes on, not what it computes.
#: ``trials`` may only grow (the replay buffer grows with it); ``run_dir`` is where the folder is now.
RESUMABLE_KEYS = ("trials", "resume", "stop_after_trial", "device", "threads", "logger.*", "progress", "collect_chunk",
                  "run_dir")
#: The files whose temporary copies a run may leave behind when killed mid-write.
_WRITTEN = (CHECKPOINT, PREVIOUS, "config.yaml", "metrics.csv", "metrics.json")


class RunFolderError(RuntimeError):
    """The folder holds another run, or the run it holds has other settings."""


class RunFolderBusyError(RunFolderError):
    """Another live process is running in the folder."""


# --- resume ------------------------------------------------------------------------------------
def flatten(node, sep: str = ".") -> dict:
    """A nested mapping as one level of joined keys; a leaf keeps its value, an empty mapping
    leaves no key.

    Example:
        >>> flatten({"seed": 0, "planner": {"horizon": 15, "noise": {"std": 0.4}}, "fit": {}})
        {'seed': 0, 'planner.horizon': 15, 'planner.noise.std': 0.4}
        >>> flatten({"planner": {"horizon": 15}}, sep="/")
        {'planner/horizon': 15}
    """
    out = {}
    for key, value in node.items():
        if isinstance(value, Mapping):
            out.update({f"{key}{sep}{inner}": leaf for inner, leaf in flatten(value, sep).items()})
        else:
            out[key] = value
    return out


def _resumable(key: str) -> bool:
    return any(key == k or (k.endswith(".*") and key.startswith(k[:-1])) for k in RESUMABLE_KEYS)


def changed_settings(saved: dict, now: dict, absent_means: dict | None = None) -> list[str]:
    """Each setting that differs between a checkpoint's config and the new one and may not change
    on resume (:data:`RESUMABLE_KEYS`), as ``"key: before -> now"``; ``trials`` may only grow.
    ``absent_means``: for keys added after the checkpoint was written, the value the run had
    without them (``{"planner.propagation": "sample"}``), so that today's config with that value
    resumes it.

    Example:
        >>> changed_settings({"seed": 0, "trials": 3, "logger": {"backend": "csv"}},
        ...                  {"seed": 7, "trials": 5, "logger": {"backend": "none"}})
        ['seed: 0 in the checkpoint -> 7 now']
        >>> changed_settings({"trials": 3}, {"trials": 2})
        ['trials: 3 in the checkpoint -> 2 now (trials may only grow on resume)']
        >>> changed_settings({"seed": 0}, {"seed": 0, "mode": "mean"}, absent_means={"mode": "sample"})
        ["mode: 'sample' (absent) in the checkpoint -> 'mean' now"]
    """
    before, after, missing = flatten(saved), flatten(now), "(absent)"
    assumed = {key: value for key, value in (absent_means or {}).items() if key not in before}
    out = []
    for key in sorted(before.keys() | after.keys()):
        a, b = before.get(key, assumed.get(key, missing)), after.get(key, missing)
        if key == "trials":
            if isinstance(a, int) and isinstance(b, int) and b < a:
                out.append(f"trials: {a} in the checkpoint -> {b} now (trials may only grow on resume)")
        elif not _resumable(key) and not (a == b and isinstance(a, bool) == isinstance(b, bool)):  # True is not 1
            out.append(f"{key}: {a!r}{' (absent)' if key in assumed else ''} in the checkpoint -> {b!r} now")
    return out


def rng_state() -> dict:
    """torch's, numpy's and Python's global RNG states as tensors and plain data."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    return {"torch": torch.get_rng_state(),
            "numpy": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                      "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
            "python": random.getstate()}


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached_gaussian"]))
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))


def transitions_state(buffer) -> dict:
    """A replay buffer's transitions as plain nested dicts of tensors (its storage order)."""
    size = len(buffer)
    return {"size": size, "data": buffer[:].to_dict() if size else None}


def restore_transitions(buffer, state: dict) -> None:
    """Refill an empty ``buffer`` with :func:`transitions_state`'s transitions; ``buffer`` may be larger
    than the one they came from (a resume with more trials grows it)."""
    from tensordict import TensorDict

    if state["size"]:
        buffer.extend(TensorDict(state["data"], batch_size=[state["size"]]))


class RunFolder:
    """One run's folder: held under a lock for the run's life, opened with the run's config.

    Use it as a context manager (the lock); :meth:`open` then says whether there is a run to
    resume and returns its checkpoint, :meth:`save` writes the next one.

    Args:
        path: the run folder; created if missing.

    Example:
        >>> import tempfile
        >>> folder = RunFolder(tempfile.mkdtemp()).__enter__()  # what ``with RunFolder(path) as folder:`` does
        >>> folder.open({"seed": 0}, resume=False) is None  # a new run
        True
        >>> folder.save({"trial": 0})
        >>> RunFolder(folder.path).__enter__()  # a second run in the same folder  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        run_folder.RunFolderBusyError: run folder ... is in use by another run: PID ...
        >>> folder.open({"seed": 7}, resume=True)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        run_folder.RunFolderError: resume=true refuses to continue the run in ... with other settings: seed: 0 in the checkpoint -> 7 now. ...
        >>> folder.open({"seed": 0}, resume=True)["trial"]
        0
        >>> folder.__exit__(None, None, None)
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.config: dict | None = None
        self.stale_lock: dict | None = None  # the dead holder whose lock this run took over
        self._fd: int | None = None
        self._rotate = True  # whether checkpoint.pt is good enough to become checkpoint.prev.pt

    # --- the lock ----------------------------------------------------------------------------
    def __enter__(self) -> "RunFolder":
        self.path.mkdir(parents=True, exist_ok=True)
        if fcntl is None:
            return self
        lock = self.path / LOCK
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = self._holder(fd)
            os.close(fd)
            since = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(holder["started"])) if "started" in holder else "?"
            raise RunFolderBusyError(
                f"run folder {self.path} is in use by another run: PID {holder.get('pid', '(starting)')} on "
                f"{holder.get('host', '?')}, since {since} (lock file {lock}). Wait for it to end, or choose another "
                "run_dir") from None
        previous = self._holder(fd)
        if previous.get("pid") is not None:  # written by a run that died holding it
            self.stale_lock = previous
            print(f"{lock}: taking over the stale lock of PID {previous['pid']} (that process is gone)")
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "started": time.time()}).encode(), 0)
        os.fsync(fd)
        self._fd = fd
        for name in _WRITTEN:  # temporary files of a killed writer: no live one can hold them now
            for tmp in self.path.glob(f".{name}.*.tmp"):
                _remove(tmp)
        return self

    def __exit__(self, *exc) -> None:
        if self._fd is not None:
            os.ftruncate(self._fd, 0)  # the file stays: deleting it would let two runs lock two files
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    @staticmethod
    def _holder(fd: int) -> dict:
        try:
            return json.loads(os.pread(fd, 4096, 0) or b"{}")
        except ValueError:
            return {}

    # --- resume and save ---------------------------------------------------------------------
    def open(self, config: dict, *, resume: bool, absent_means: dict | None = None) -> dict | None:
        """The checkpoint to continue from, or ``None`` for a new run.

        Refuses (:class:`RunFolderError`) a new run in a folder that holds one, and a resume whose
        ``config`` (resolved, plain) changes a setting other than :data:`RESUMABLE_KEYS`, naming
        each (``absent_means``: see :func:`changed_settings`). A damaged ``checkpoint.pt`` falls
        back to ``checkpoint.prev.pt`` with a warning.
        """
        self.config = config
        current, previous = self.path / CHECKPOINT, self.path / PREVIOUS
        if not (current.exists() or previous.exists()):
            if resume:
                print(f"resume=true but {current} does not exist: starting a new run")
            return None
        if not resume:
            raise RunFolderError(
                f"{self.path} already holds a run ({CHECKPOINT}): pass resume=true to continue it with its settings, "
                "or choose another run_dir (or delete that folder) for a new run")
        state = self.load_latest()
        changed = changed_settings(state.get("config", {}), config, absent_means)
        if changed:
            raise RunFolderError(
                f"resume=true refuses to continue the run in {self.path} with other settings: " + "; ".join(changed)
                + f". Only {', '.join(RESUMABLE_KEYS)} may change on resume (trials only up): resume with the "
                "checkpoint's settings, or choose another run_dir for a new run")
        return state

    def load_latest(self) -> dict:
        """``checkpoint.pt``, or ``checkpoint.prev.pt`` when the former is damaged or missing."""
        current, previous = self.path / CHECKPOINT, self.path / PREVIOUS
        try:
            return load_checkpoint(current)
        except CheckpointError as err:
            if isinstance(err, (OldFormatCheckpointError, UnsafeCheckpointError)) or not previous.exists():
                raise
            try:
                state = load_checkpoint(previous)
            except CheckpointError as second:
                raise DamagedCheckpointError(f"no usable checkpoint in {self.path}: {err}; and {second}") from None
            message = f"{err}; resuming from {previous} (trial {state.get('trial')}) instead"
            warnings.warn(message, RuntimeWarning, stacklevel=2)
            print(message)
            self._rotate = False  # keep the good previous checkpoint until a good current one exists
            return state

    def save(self, state: dict) -> None:
        """Write ``state`` with the run's config as ``checkpoint.pt``, the last one kept as ``checkpoint.prev.pt``."""
        save_checkpoint({"format": FORMAT, "config": self.config, **state}, self.path / CHECKPOINT,
                        previous=self.path / PREVIOUS if self._rotate else None)
        self._rotate = True
