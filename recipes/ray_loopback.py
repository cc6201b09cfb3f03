"""Ray on this machine only: a local Ray bound to 127.0.0.1 that sends nothing off the machine, or
a running cluster (``recipes/sweep.py`` runs its grid in :func:`ray_session`)."""
from __future__ import annotations

import contextlib
import logging
import os
from pathlib import Path
from unittest import mock

import ray
import ray._private.ray_constants as ray_constants

from torchrl_cady.checks import check_number

RECIPES_DIR = str(Path(__file__).resolve().parent)
LOOPBACK = "127.0.0.1"
_PROXY_VARS = ("http_proxy", "HTTP_PROXY", "https_proxy", "HTTPS_PROXY")
_CLOSED_PORT = f"http://{LOOPBACK}:9"  # discard: normally closed, so a request fails at once, on this machine


@contextlib.contextmanager
def _environ(values: dict):
    saved = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                del os.environ[k]
            else:
                os.environ[k] = v


@contextlib.contextmanager
def ray_session(address: str | None = None, *, num_cpus: int | None = None, object_store_mb: int = 100,
                worker_niceness: int = 0):
    """Ray for a sweep: with ``address=None`` a new local Ray on this machine, bound to 127.0.0.1;
    otherwise the running cluster at ``address`` (``auto`` on one of its nodes). Shut down on exit,
    unless Ray was already initialised, which leaves it to its owner.

    ``worker_niceness`` is the runs' ``nice`` value. Ray's own default, 15, lets any other
    process on the machine take the CPU from them: ``tests/test_sweep.py``'s Ray test took 16 s
    on an idle 2-core machine, 344 s beside two busy loops at nice 15 and 31 s at 0 (one of its
    tiny runs outside Ray: 6.7 s idle, 11.6 s beside the loops)."""
    worker_niceness = check_number("worker_niceness", worker_niceness, low=0, high=19, integer=True)
    if ray.is_initialized():
        yield
        return
    # The runs import the recipe modules from this folder, on whichever node they land.
    worker_env = {"PYTHONPATH": os.pathsep.join(filter(None, [RECIPES_DIR, os.environ.get("PYTHONPATH")])),
                  "RAY_worker_niceness": str(worker_niceness)}
    overlay, loopback_only = {"RAY_USAGE_STATS_ENABLED": "0"}, contextlib.nullcontext()
    if address is None:
        # Ray's processes inherit the overlay when ray.init starts them. Without the cluster flag
        # (read by Ray on import, so patched here too: torchrl imports Ray first) Ray swaps
        # 127.0.0.1 for the machine's address and its servers listen on every interface. The
        # proxy: Ray's dashboard process, started even with include_dashboard=False, asks the cloud
        # metadata endpoints (169.254.169.254, metadata.google.internal) which cloud it is on, usage
        # stats or not; pointed at a closed loopback port, nothing leaves the machine. The runs get
        # the machine's own proxy settings back through the runtime_env.
        overlay |= {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "no_proxy": "", "NO_PROXY": ""}
        overlay |= {k: _CLOSED_PORT for k in _PROXY_VARS}
        worker_env |= {k: os.environ.get(k, "") for k in (*_PROXY_VARS, "no_proxy", "NO_PROXY")}
        loopback_only = mock.patch.object(ray_constants, "ENABLE_RAY_CLUSTER", False)
    quiet = dict(configure_logging=True, logging_level=logging.WARNING, log_to_driver=True)
    with _environ(overlay), loopback_only:
        if address is None:
            ray.init(address="local", num_cpus=num_cpus or os.cpu_count(), include_dashboard=False,
                     _node_ip_address=LOOPBACK, object_store_memory=object_store_mb * 2**20,
                     runtime_env={"env_vars": worker_env}, **quiet)
            if ray.util.get_node_ip_address() != LOOPBACK:
                ray.shutdown()
                raise RuntimeError(f"the local Ray took {ray.util.get_node_ip_address()} as its address, not 127.0.0.1")
        else:
            ray.init(address=address, runtime_env={"env_vars": worker_env}, **quiet)
    try:
        yield
    finally:
        ray.shutdown()
