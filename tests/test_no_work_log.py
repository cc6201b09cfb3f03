"""No work log in the project: no tracked text file cites a work session or an issue by number.

Rules and results are stated as what they are, with their version; git and CHANGELOG.md hold
the history.
"""
import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# built from pieces, so that this file does not match itself
WORDS = "|".join(["ses" + "sion", "is" + "sue"])
PATTERN = re.compile(rf"(?<![a-z])(?:{WORDS})[ _-]?\d+", re.IGNORECASE)


def tracked_files():
    names = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, check=True, capture_output=True).stdout.split(b"\0")
    return [ROOT / name.decode() for name in names if name]


def tracked_text_files():
    for path in tracked_files():
        if not path.is_file():
            continue
        data = path.read_bytes()
        if b"\0" in data[:8192]:
            continue  # binary (figures, inventories)
        yield path, data.decode("utf-8", errors="replace")


def test_the_pattern_finds_what_it_must():
    assert PATTERN.search("as measured in Ses" + "sion 12: soft gates")
    assert PATTERN.search("see is" + "sue 39")
    assert PATTERN.search("recipe_pusher_ses" + "sion24.png")
    assert not PATTERN.search("a training session, 12 seeds") and not PATTERN.search("no issues")


def test_no_tracked_text_file_cites_a_session_or_an_issue_number():
    found = [f"{path.relative_to(ROOT)}:{text.count(chr(10), 0, m.start()) + 1}: {m.group(0)}"
             for path, text in tracked_text_files() for m in PATTERN.finditer(text)]
    found += [f"{path.relative_to(ROOT)} (file name)" for path in tracked_files() if PATTERN.search(path.name)]
    assert not found, f"{len(found)} work-log citations, first ones:\n" + "\n".join(found[:40])
