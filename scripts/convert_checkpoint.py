"""Convert a recipe checkpoint of the old format (a plain ``torch.save`` pickle) to the checked one.

    python scripts/convert_checkpoint.py runs/cartpole/cady_seed0/checkpoint.pt [--config CONFIG.yaml]

The old file is read with ``torch.load(weights_only=True)``, allowing only the numpy types of its
RNG state, so converting runs no code from the file either: a file that needs more is refused.
The run's settings come from ``config.yaml`` beside the checkpoint (old runs rewrote that file on
every resume, whatever the checkpoint held: check it is the run's, or pass ``--config``); the
models are rebuilt from them to add the settings the new format saves with the weights. The old
file is kept as ``checkpoint.pt.old``; then ``resume=true`` works on the folder as before.
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))
import run_folder as RF  # noqa: E402

#: All an old checkpoint holds besides tensors and plain data: numpy's RNG state (an uint32 array).
NUMPY_RNG = [np._core.multiarray._reconstruct, np.ndarray, np.dtype, type(np.dtype(np.uint32))]


def convert(path: str | Path, config: str | Path | None = None) -> Path:
    """Write the checked checkpoint at ``path`` from the old one there (kept as ``<path>.old``)."""
    from omegaconf import OmegaConf

    import utils_cady_mbrl as U

    path = Path(path)
    try:
        RF.load_checkpoint(path)
        raise SystemExit(f"{path} is already a checkpoint of the checked format: nothing to convert")
    except RF.OldFormatCheckpointError:
        pass
    try:
        with torch.serialization.safe_globals(NUMPY_RNG):
            old = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        raise SystemExit(f"{path} holds more than tensors, plain data and numpy's RNG state; refused without "
                         f"running it ({str(err).splitlines()[-1]})") from None
    config = Path(config) if config is not None else path.parent / "config.yaml"
    cfg = OmegaConf.load(config)
    task = U.resolve_task(cfg)
    f_c, f_d = U.make_world_models(cfg, task)
    new = {"format": RF.FORMAT, "config": OmegaConf.to_container(cfg, resolve=True)}
    for key, model in (("f_c", f_c), ("f_d", f_d)):
        if model is None:
            new[key] = None
            continue
        missing, unexpected = model.load_state_dict(old[key], strict=False)
        if unexpected or any(not k.endswith("_extra_state") for k in missing):
            raise SystemExit(f"{path}: {key} does not fit the model of {config} (missing {missing}, unexpected "
                             f"{unexpected}); pass the run's own config with --config")
        new[key] = model.state_dict()  # now with its settings
    buffer = U.make_replay_buffer(cfg.task.random_steps + cfg.trials * cfg.task.max_steps)
    buffer.load_state_dict(old["buffer"])
    kind, keys, pos, has_gauss, cached = old["rng"]["numpy"]
    rng = dict(old["rng"], numpy={"kind": kind, "keys": torch.from_numpy(np.asarray(keys).astype(np.int64)),
                                  "pos": int(pos), "has_gauss": int(has_gauss), "cached_gaussian": float(cached)})
    new.update({k: old[k] for k in ("trial", "rows", "wall_s", "optim", "logger")},
               buffer=RF.transitions_state(buffer), rng=rng)
    os.replace(path, path.with_name(path.name + ".old"))
    RF.save_checkpoint(new, path)
    return path


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", help="the old checkpoint.pt (or its run folder)")
    parser.add_argument("--config", help="the run's config (default: config.yaml beside the checkpoint)")
    args = parser.parse_args(argv)
    path = Path(args.checkpoint)
    path = path / RF.CHECKPOINT if path.is_dir() else path
    convert(path, args.config)
    print(f"converted {path} (the old file is {path.name}.old)")


if __name__ == "__main__":
    main()
