"""
Reading a run folder and plotting the structure
===============================================

The recipe ``recipes/cady_mbrl.py`` writes everything a run produces into one folder
(``runs/cartpole/cady_seed0/`` by default). This tutorial makes a tiny run of its own, with the
same ``train`` function that ``python recipes/cady_mbrl.py`` calls, and reads back what it wrote:
the metrics, the TensorBoard scalars, the checkpoint and the learned structure.
"""

# %%
# A tiny run of the recipe
# ------------------------
# ``train(cfg)`` takes the Hydra config the command line would build; here it is composed in
# process from ``recipes/config/cartpole.yaml`` with overrides that make two short planner trials.
# ``logger.backend=tensorboard`` writes TensorBoard event files (the default, ``wandb``, writes an
# offline wandb run).
import json
import sys
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt
import torch
from hydra import compose, initialize_config_dir

import torchrl_cady

RECIPES = Path(torchrl_cady.__file__).resolve().parents[1] / "recipes"  # beside the package, in the repository
sys.path.insert(0, str(RECIPES))
import cady_mbrl  # noqa: E402  (the recipe, imported from its folder)

run_dir = Path(tempfile.mkdtemp(prefix="cady_run_"))
overrides = [
    "trials=2", "task.random_steps=100", "task.max_steps=30", "fit.epochs=3",
    "planner.population=50", "planner.horizon=6", "planner.iterations=2",
    "model.ig_samples=200", "model.ig_steps=8", "progress=false",
    "logger.backend=tensorboard", f"run_dir={run_dir}",
]
with initialize_config_dir(config_dir=str(RECIPES / "config"), version_base=None):
    cfg = compose(config_name="cartpole", overrides=overrides)
results = cady_mbrl.train(cfg)
print("returns by trial:", [round(r, 1) for r in results["returns"]])

# %%
# What is in the folder
# ---------------------
for path in sorted(run_dir.rglob("*")):
    if path.is_file():
        print(f"{path.relative_to(run_dir)}  ({path.stat().st_size:,} bytes)")

# %%
# ``metrics.json`` (and the same rows in ``metrics.csv``) has one row per trial; trial 0 is the
# random one. Metric names are grouped by prefix: ``train/``, ``model/``, ``causal/``, ``time/``.
rows = json.loads((run_dir / "metrics.json").read_text())
for row in rows:
    print({k: round(v, 3) if isinstance(v, float) else v for k, v in row.items()
           if k in ("trial", "train/return", "model/nll_heldout", "causal/auroc", "time/trial_s")})

# %%
# The TensorBoard scalars
# -----------------------
# The scalars lie in ``logs/<task>_<model>_seed<seed>/`` (the hyperparameters in a subfolder of
# it that TensorBoard's HPARAMS tab reads); ``tensorboard --logdir`` on the run folder shows
# them. They can also be read back in Python:
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

events_dir = run_dir / "logs" / f"{cfg.task.name}_{cfg.model.name}_seed{cfg.seed}"
print("tensorboard --logdir", run_dir)
scalars = EventAccumulator(str(events_dir))
scalars.Reload()
print([(e.step, e.value) for e in scalars.Scalars("train/return")])

# %%
# A learning curve from the rows:
fig, ax = plt.subplots(figsize=(4.5, 2.8))
ax.plot([r["trial"] for r in rows], [r["train/return"] for r in rows], marker="o")
ax.set_xlabel("trial")
ax.set_ylabel("return")
ax.set_title("tiny run: return per trial")
fig.tight_layout()

# %%
# The structure from the checkpoint
# ---------------------------------
# ``checkpoint.pt`` holds tensors and plain data only (the models' state dicts among them), behind
# a digest line: ``run_folder.load_checkpoint`` checks the digest and unpickles with
# ``weights_only=True``, so reading a run folder never runs code from it. f^D's ``structure`` is a
# :class:`~torchrl_cady.causal.CausalStructure` module, so loading the state dict into a model
# built the same way restores its edge probabilities and variable names.
import run_folder  # noqa: E402  (recipes/run_folder.py)
from torchrl_cady.envs import get_task
from torchrl_cady.world_models import CADYWorldModel

checkpoint = run_folder.load_checkpoint(run_dir / "checkpoint.pt")
print("trial", checkpoint["trial"], "| keys:", sorted(checkpoint))
task = get_task(cfg.task.name)
f_d = CADYWorldModel.from_preset(cfg.task.preset, task.state_names, task.action_names)
f_d.load_state_dict(checkpoint["f_d"])
structure = f_d.structure
print(structure)
assert torch.allclose(structure.probs, torch.tensor(results["structure"]))

# %%
# The heatmap is the one the recipe saves as ``structure.png``: rows are inputs, columns the
# next-state deltas they may cause (``[input, output]``), beside the cartpole's true graph.
structure.plot(truth=task.truth(), title="f^D's structure after trial 2")

# %%
# The folder was a temporary one; a real run's stays in ``runs/``.
import shutil

shutil.rmtree(run_dir)
