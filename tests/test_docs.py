"""The repo is self-contained, and frames change in one place.

* No reference leaves the repo: a user who clones it has no briefing notes, no sibling directories, no
  issue tracker numbers and no names of the people who wrote it. Every file in the tree is read.
* Every relative link of a Markdown file resolves to a file of the repo.
* Values named in the NED frame live in ``links/`` (the transports, where ``links/frames.py`` converts) and in
  ``sitl/`` (the emulated autopilot, which speaks NED as a real one does). The control core, the simulated world
  and the mission app are ENU only (docs/frames.md).
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SKIP_DIRS = {".git", ".venv", "venv", "runs", "build", "dist", "__pycache__", ".pytest_cache", ".hypothesis",
             ".ruff_cache", ".mypy_cache", "node_modules"}
TEXT_SUFFIXES = {".py", ".md", ".toml", ".txt", ".cfg", ".ini", ".yaml", ".yml", ".json", ".sh", ".json5", ""}

#: What a reference that leaves the repo looks like (split so that this file does not match itself).
OUTSIDE = {
    "a sibling directory": re.compile(r"\.\./" + r"shared|/work" + r"/"),
    "a briefing note": re.compile(r"\b(DESIGN|MAVLINK|STYLE)" + r"\.md\b"),
    "a notes/ file": re.compile(r"\bnotes" + r"/"),
    "an issue number": re.compile(r"\bissues?\s*#?" + r"\d+", re.IGNORECASE),
    "a person": re.compile(r"\bengineer\s+[A-Z]\b|\bmission " + r"engineer\b"),
}


def repo_files() -> list[Path]:
    out = []
    for p in ROOT.rglob("*"):
        rel = p.relative_to(ROOT)
        if any(part in SKIP_DIRS or part.endswith(".egg-info") for part in rel.parts):
            continue
        if p.is_file() and p.suffix in TEXT_SUFFIXES and p.stat().st_size < 2_000_000:
            out.append(p)
    return out


def test_the_tree_is_scanned() -> None:
    names = {p.relative_to(ROOT).as_posix() for p in repo_files()}
    assert {"README.md", "pyproject.toml", "control/safety.py", "docs/method.md", ".ci/run"} <= names


def test_no_reference_leaves_the_repo() -> None:
    me = Path(__file__).resolve()
    found = []
    for p in repo_files():
        if p.resolve() == me:
            continue
        try:
            text = p.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
        for lineno, line in enumerate(text.splitlines(), 1):
            for what, pattern in OUTSIDE.items():
                if m := pattern.search(line):
                    found.append(f"{p.relative_to(ROOT)}:{lineno}: {what}: {m.group(0)!r}")
    assert not found, "references that leave the repo:\n" + "\n".join(found)


LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")


def test_markdown_links_resolve() -> None:
    broken = []
    for p in repo_files():
        if p.suffix != ".md":
            continue
        for target in LINK.findall(p.read_text(encoding="utf-8")):
            if re.match(r"^[a-z]+:", target) or target.startswith("#"):
                continue
            path = target.split("#", 1)[0]
            if not (p.parent / path).exists():
                broken.append(f"{p.relative_to(ROOT)}: {target}")
    assert not broken, "links to files that do not exist:\n" + "\n".join(broken)


def test_docs_index_every_doc() -> None:
    """Every page under docs/ is reachable from the README."""
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    missing = [p.name for p in (ROOT / "docs").glob("*.md") if f"docs/{p.name}" not in readme]
    assert not missing, f"docs not linked from the README: {missing}"


NED_NAME = re.compile(r"\b\w+_ned\b|\b\w+_NED\b|\bned_\w+|\bned_to_enu\b|\benu_to_ned\b")
#: MAVLink names that carry NED in their spelling but are identifiers of the protocol, not values.
PROTOCOL_NAMES = re.compile(r"\b(?:MAV_FRAME_\w+|SET_POSITION_TARGET_LOCAL_NED|LOCAL_POSITION_NED|"
                            r"POSITION_TARGET_LOCAL_NED|MAVLINK_MSG_ID_\w+)\b")


@pytest.mark.parametrize("package", ["control", "sim", "mission"])
def test_frames_change_only_in_links(package: str) -> None:
    hits = []
    for p in sorted((ROOT / package).rglob("*.py")):
        for lineno, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1):
            code = PROTOCOL_NAMES.sub("", line.split("#", 1)[0])
            if m := NED_NAME.search(code):
                hits.append(f"{p.relative_to(ROOT)}:{lineno}: {m.group(0)}")
    assert not hits, f"NED-frame values outside links/ and sitl/:\n" + "\n".join(hits)


def test_the_ned_detector_finds_a_sign_flip_helper() -> None:
    """The frame test above can fail: it sees the names a NED conversion would use."""
    for line in ("v_ned = enu_to_ned(v_enu)", "z_ned = -p[2]", "x = ned_to_enu(y)"):
        assert NED_NAME.search(PROTOCOL_NAMES.sub("", line)), line
    assert not NED_NAME.search(PROTOCOL_NAMES.sub("", "msg = 'SET_POSITION_TARGET_LOCAL_NED'"))
