"""Ray on this machine only: a local Ray bound to 127.0.0.1 that sends nothing off the machine, or
a running cluster (``recipes/sweep.py`` runs its grid in :func:`ray_session`).

The local Ray is ``ray.init(address="local", _node_ip_address="127.0.0.1",
include_dashboard=False)`` in a process whose environment held :data:`LOCAL_ONLY` when it imported
Ray: ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``, the switch Ray reads on import to run on this machine
only (without it Ray swaps 127.0.0.1 for the machine's address and its servers listen on every
interface). ``recipes/sweep.py`` sets it before its imports; a process that imported Ray without
it is refused, naming the variable.
"""
from __future__ import annotations

import contextlib
import logging
import os
from pathlib import Path

import ray

from torchrl_cady.checks import check_number

RECIPES_DIR = str(Path(__file__).resolve().parent)
LOOPBACK = "127.0.0.1"
#: The environment a process needs when it imports Ray, for its local Ray to stay on the loopback address.
LOCAL_ONLY = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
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
    tiny runs outside Ray: 6.7 s idle, 11.6 s beside the loops).

    Raises:
        RuntimeError: ``address=None`` in a process that imported Ray without :data:`LOCAL_ONLY`.
    """
    worker_niceness = check_number("worker_niceness", worker_niceness, low=0, high=19, integer=True)
    if ray.is_initialized():
        yield
        return
    # The runs import the recipe modules from this folder, on whichever node they land.
    worker_env = {"PYTHONPATH": os.pathsep.join(filter(None, [RECIPES_DIR, os.environ.get("PYTHONPATH")])),
                  "RAY_worker_niceness": str(worker_niceness)}
    overlay = {"RAY_USAGE_STATS_ENABLED": "0"}
    if address is None:
        if ray.util.get_node_ip_address() != LOOPBACK:  # Ray's choice of this node's address, before init
            raise RuntimeError(
                f"Ray in this process takes {ray.util.get_node_ip_address()} as this machine's address, so a local Ray "
                f"would listen on every interface: set {' '.join(f'{k}={v}' for k, v in LOCAL_ONLY.items())} in the "
                "environment before Ray is imported (recipes/sweep.py does), or pass an address")
        # Ray's processes inherit the overlay when ray.init starts them. The proxy: Ray's dashboard
        # process, started even with include_dashboard=False, asks the cloud metadata endpoints
        # (169.254.169.254, metadata.google.internal) which cloud it is on, usage stats or not;
        # pointed at a closed loopback port, nothing leaves the machine. The runs get the machine's
        # own proxy settings back through the runtime_env.
        overlay |= {**LOCAL_ONLY, "no_proxy": "", "NO_PROXY": "", **{k: _CLOSED_PORT for k in _PROXY_VARS}}
        worker_env |= {k: os.environ.get(k, "") for k in (*_PROXY_VARS, "no_proxy", "NO_PROXY")}
    quiet = dict(configure_logging=True, logging_level=logging.WARNING, log_to_driver=True)
    with _environ(overlay):
        if address is None:
            ray.init(address="local", num_cpus=num_cpus or os.cpu_count(), include_dashboard=False,
                     _node_ip_address=LOOPBACK, object_store_memory=object_store_mb * 2**20,
                     runtime_env={"env_vars": worker_env}, **quiet)
        else:
            ray.init(address=address, runtime_env={"env_vars": worker_env}, **quiet)
    try:
        yield
    finally:
        ray.shutdown()
