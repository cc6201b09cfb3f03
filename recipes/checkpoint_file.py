"""The checkpoint file: tensors and plain data behind a digest, written atomically.

A checkpoint is one header line, ``TORCHRL_CADY_CHECKPOINT 1 sha256=<hex> bytes=<n>``, then the
``torch.save`` bytes of tensors and plain data only (dict, list, tuple, str, int, float, bool,
None), read back with ``torch.load(weights_only=True)``: loading never runs code, and anything
else is refused. The digest catches a flipped bit or a cut-off file; the error names the file.
Every file here is written atomically: to a uniquely named temporary file beside it (two writers
of one path never share a temporary file), flushed to disk, then renamed over the target.
:mod:`run_folder` builds the run folder (previous checkpoint, lock, resume checks) on these.

Example:
    >>> import tempfile
    >>> folder = Path(tempfile.mkdtemp())
    >>> save_checkpoint({"trial": 3, "w": torch.ones(2)}, folder / "checkpoint.pt")
    >>> load_checkpoint(folder / "checkpoint.pt")["trial"]
    3
    >>> (folder / "checkpoint.pt").write_bytes(b"cut")  # doctest: +ELLIPSIS
    3
    >>> load_checkpoint(folder / "checkpoint.pt")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    checkpoint_file.DamagedCheckpointError: .../checkpoint.pt is damaged or no checkpoint at all: it lacks the checkpoint header
"""
from __future__ import annotations

import hashlib
import io
import os
import pickle
import tempfile
import uuid
from pathlib import Path
from typing import Any

import torch

__all__ = [
    "CheckpointError", "DamagedCheckpointError", "OldFormatCheckpointError", "UnsafeCheckpointError",
    "atomic_write_bytes", "atomic_write_text", "checkpoint_bytes", "save_checkpoint", "load_checkpoint",
    "load_checkpoint_bytes",
]

MAGIC, FORMAT = b"TORCHRL_CADY_CHECKPOINT", "1"


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message names the file and why."""


class DamagedCheckpointError(CheckpointError):
    """Cut off, a flipped bit, or not a checkpoint at all (the digest or the header says so)."""


class OldFormatCheckpointError(CheckpointError):
    """A checkpoint of the pickled format before this one; ``scripts/convert_checkpoint.py`` converts it."""


class UnsafeCheckpointError(CheckpointError):
    """A checkpoint holding objects other than tensors and plain data: refused without running them."""


# --- atomic writes -----------------------------------------------------------------------------
def atomic_write_bytes(data: bytes, path: str | Path) -> None:
    """Write ``data`` to ``path`` through a unique temporary file beside it, flushed, then renamed."""
    path = Path(path)
    tmp = _write_temp(path, data)
    try:
        os.replace(tmp, path)
    except BaseException:
        _remove(tmp)
        raise
    _fsync_dir(path.parent)


def atomic_write_text(text: str, path: str | Path) -> None:
    atomic_write_bytes(text.encode(), path)


def _write_temp(path: Path, data: bytes) -> Path:
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
    except BaseException:
        _remove(Path(name))
        raise
    return Path(name)


def _remove(path: Path) -> None:
    try:
        path.unlink()
    except FileNotFoundError:
        pass


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


# --- checkpoints -------------------------------------------------------------------------------
def checkpoint_bytes(obj: Any, name: str = "the checkpoint") -> bytes:
    """``obj`` (tensors and plain data only) in the checkpoint format: header line, then payload.

    The payload is read back with ``weights_only=True`` first: an object that could not be loaded
    safely fails here, at save time, not when a run resumes.
    """
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    payload = buffer.getvalue()
    try:
        torch.load(io.BytesIO(payload), weights_only=True)
    except pickle.UnpicklingError as err:
        raise TypeError(f"a checkpoint holds tensors and plain data only; {name} would not load safely: "
                        f"{str(err).splitlines()[-1]}") from None
    header = f"{MAGIC.decode()} {FORMAT} sha256={hashlib.sha256(payload).hexdigest()} bytes={len(payload)}\n"
    return header.encode() + payload


def save_checkpoint(obj: Any, path: str | Path, *, previous: str | Path | None = None) -> None:
    """Write ``obj`` (tensors and plain data only) as a checkpoint at ``path``, atomically.

    With ``previous``, the checkpoint ``path`` held until now is kept there (a hard link, so
    ``path`` exists at every moment).
    """
    path = Path(path)
    tmp = _write_temp(path, checkpoint_bytes(obj, str(path)))
    try:
        # (rename does nothing when both names are already one file: a run killed between the two renames)
        if previous is not None and path.exists() and not (Path(previous).exists() and os.path.samefile(path, previous)):
            previous = Path(previous)
            link = previous.with_name(f".{previous.name}.{os.getpid()}.{uuid.uuid4().hex}.tmp")
            try:
                os.link(path, link)
            except OSError:  # a file system without hard links
                shutil.copyfile(path, link)
            os.replace(link, previous)
        os.replace(tmp, path)
    except BaseException:
        _remove(tmp)
        raise
    _fsync_dir(path.parent)


def load_checkpoint(path: str | Path, *, map_location: str | torch.device = "cpu") -> Any:
    """The object saved by :func:`save_checkpoint` at ``path``, verified against its digest and
    unpickled with ``weights_only=True``. Raises a :class:`CheckpointError` naming ``path``."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise CheckpointError(f"{path} does not exist") from None
    return load_checkpoint_bytes(data, path, map_location=map_location)


def load_checkpoint_bytes(data: bytes, name: str | Path = "the checkpoint", *,
                          map_location: str | torch.device = "cpu") -> Any:
    """:func:`load_checkpoint` on bytes in memory; ``name`` is what the errors call them."""
    path = name
    if not data.startswith(MAGIC + b" "):
        if data[:4] == b"PK\x03\x04" or data[:1] == b"\x80":
            raise OldFormatCheckpointError(
                f"{path} is a checkpoint in the old format (a torch.save pickle, readable only with "
                "torch.load(weights_only=False), which runs any code the file holds): refused. If you made it "
                f"yourself, convert it once with: python scripts/convert_checkpoint.py {path}")
        raise DamagedCheckpointError(f"{path} is damaged or no checkpoint at all: it lacks the checkpoint header")
    end = data.find(b"\n")
    try:
        fields = data[:end].decode("ascii").split() if end > 0 else []
        values = dict(f.split("=", 1) for f in fields[2:])
        digest, size = values["sha256"], int(values["bytes"])
    except (UnicodeDecodeError, ValueError, KeyError):
        raise DamagedCheckpointError(f"{path} is damaged: its header line is cut off or garbled") from None
    if fields[1] != FORMAT:
        raise CheckpointError(f"{path} has checkpoint format {fields[1]}; this code reads format {FORMAT}")
    payload = data[end + 1:]
    if len(payload) != size:
        raise DamagedCheckpointError(f"{path} is damaged: cut off after {len(payload)} of its {size} payload bytes")
    if hashlib.sha256(payload).hexdigest() != digest:
        raise DamagedCheckpointError(
            f"{path} is damaged: its content does not match its sha256 digest (a flipped bit or a partial copy)")
    try:
        return torch.load(io.BytesIO(payload), map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as err:
        reason = next((line for line in str(err).splitlines() if "GLOBAL" in line or "Unsupported" in line), "")
        raise UnsafeCheckpointError(f"{path} holds objects other than tensors and plain data; refused without "
                                    f"running them. {reason.strip()}") from None
    except Exception as err:  # the digest matched, so this file was written so
        raise CheckpointError(f"{path} cannot be read: {type(err).__name__}: {err}") from None
