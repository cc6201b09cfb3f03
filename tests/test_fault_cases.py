"""The fault cases (tests/fault_cases.py), one test each: a clear error naming the culprit, or a
recovery equal to the fault-free run. The cases that train (a tiny reference run and resumes of
it, about a minute) run with ``FAULTS_TRAINING=1``; ``tests/test_run_folder.py`` covers their paths."""
import contextlib
import io
import os
import warnings

import pytest

import fault_cases as F

TRAINING = pytest.mark.skipif(os.environ.get("FAULTS_TRAINING") != "1",
                              reason="trains tiny runs (about a minute): FAULTS_TRAINING=1 runs it")


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    return F.Workspace(tmp_path_factory.mktemp("faults"))


def test_every_group_has_cases_and_the_names_are_distinct():
    assert len(F.CASES) >= 25 and len({c.name for c in F.CASES}) == len(F.CASES)
    for smoke in (True, False):
        assert {c.group for c in F.CASES if c.smoke or not smoke} == set(range(1, 9))


@pytest.mark.parametrize("case", [pytest.param(c, id=c.name, marks=() if c.smoke else (TRAINING, pytest.mark.slow))
                                  for c in F.CASES])
def test_fault_case(case, workspace):
    with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result, detail = case.run(workspace)
    assert result == case.kind, f"{case.name} (expected: {case.expected}): {detail}"
