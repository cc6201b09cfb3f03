"""Tests of a local Ray in a process that imported Ray without ``ray_loopback.LOCAL_ONLY``.

pytest imports Ray (through ``torchrl_cady``, for the warning filters of pyproject.toml) before
any test module can set the switch, so a test that starts a local Ray reruns itself in an
interpreter that imports the sweep recipe first, as the recipes' command lines do.
"""
import subprocess
import sys
from pathlib import Path

import ray

RECIPES = Path(__file__).resolve().parents[1] / "recipes"


def loopback_only() -> bool:
    """Whether a local Ray started by this process binds 127.0.0.1: Ray read the switch when imported."""
    return ray.util.get_node_ip_address() == "127.0.0.1"


def rerun(test_id: str, basetemp: Path) -> subprocess.CompletedProcess:
    """Run the test ``test_id`` (``path::name``) in an interpreter that imports ``sweep`` first."""
    inner = (f"import sys; sys.path.insert(0, {str(RECIPES)!r}); import sweep, pytest; "
             f"sys.exit(pytest.main(['-q', '-x', '-p', 'no:cacheprovider', '--basetemp', {str(basetemp)!r}, {test_id!r}]))")
    return subprocess.run([sys.executable, "-c", inner], cwd=RECIPES.parent, capture_output=True, text=True, timeout=1800)
