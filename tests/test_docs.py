"""The documentation stands alone: no tracked file points outside the repository, and every
relative link in the Markdown files reaches a file (and, for a #fragment, a heading) in it."""

import re
import subprocess
from pathlib import Path
from urllib.parse import unquote

import pytest

ROOT = Path(__file__).resolve().parent.parent

# Written in pieces so that this file does not match itself.
FORBIDDEN = [
    re.compile(re.escape("DESIGN" + ".md"), re.IGNORECASE),
    re.compile(re.escape(".." + "/shared")),
    re.compile(re.escape("/work" + "/shared")),
    re.compile(re.escape("sfftac-paper" + ".md")),
]
SKIP_DIRS = {".git", ".venv", "venv", "env", "build", "dist", "out", "__pycache__", ".pytest_cache", ".ruff_cache",
             ".hypothesis", "node_modules"}  # fmt: skip


def tracked_files() -> list[Path]:
    """The files git tracks; without git (an unpacked archive), every file outside SKIP_DIRS."""
    try:
        out = subprocess.run(
            ["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True, timeout=60
        ).stdout.decode()
        files = [ROOT / name for name in out.split("\0") if name]
    except (OSError, subprocess.SubprocessError):
        files = []
    if not files:
        files = [
            p
            for p in ROOT.rglob("*")
            if p.is_file()
            and not any(part in SKIP_DIRS or part.endswith(".egg-info") for part in p.relative_to(ROOT).parts)
        ]
    return [p for p in files if p.is_file()]


def markdown_files() -> list[Path]:
    return sorted(p for p in tracked_files() if p.suffix == ".md")


def test_no_file_points_outside_the_repository():
    hits = []
    for path in tracked_files():
        text = path.read_bytes().decode("utf-8", errors="replace")
        for pattern in FORBIDDEN:
            for m in pattern.finditer(text):
                line = text.count("\n", 0, m.start()) + 1
                hits.append(f"{path.relative_to(ROOT)}:{line}: {m.group(0)}")
    assert not hits, "references to files outside the repository:\n" + "\n".join(hits)


FENCE = re.compile(r"^(```|~~~).*?^\1", re.MULTILINE | re.DOTALL)
CODE_SPAN = re.compile(r"`[^`\n]*`")
LINK = re.compile(r"!?\[[^\]\n]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
HEADING = re.compile(r"^#{1,6}\s+(.*?)\s*#*\s*$", re.MULTILINE)


def strip_code(text: str) -> str:
    return CODE_SPAN.sub("", FENCE.sub("", text))


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: lowercase, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link in a heading keeps its text
    text = text.strip().lower().replace("`", "")
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    """Every anchor GitHub generates for the headings of `path` (repeats get -1, -2, ...)."""
    seen: dict[str, int] = {}
    result = set()
    for heading in HEADING.findall(FENCE.sub("", path.read_text(encoding="utf-8"))):
        base = slug(heading)
        k = seen.get(base, 0)
        seen[base] = k + 1
        result.add(base if k == 0 else f"{base}-{k}")
    return result


def relative_links(path: Path) -> list[str]:
    targets = LINK.findall(strip_code(path.read_text(encoding="utf-8")))
    return [t for t in targets if not re.match(r"^[a-zA-Z][a-zA-Z0-9+.-]*:", t)]  # skip http:, mailto:, ...


def test_slug_follows_github():
    assert slug("Solver: the default is ACCURATE (adaptive Tsit5, rtol = atol = 1e-8)") == (
        "solver-the-default-is-accurate-adaptive-tsit5-rtol--atol--1e-8"
    )
    assert slug("Gain tuning: `python -m tuning.optimize_gains`") == "gain-tuning-python--m-tuningoptimize_gains"
    assert slug("Settling-time bounds (eq. 13, 52-54)") == "settling-time-bounds-eq-13-52-54"


@pytest.mark.parametrize("md", markdown_files(), ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_reach_a_file_and_heading(md):
    broken = []
    for target in relative_links(md):
        file_part, _, fragment = target.partition("#")
        dest = (md.parent / unquote(file_part)).resolve() if file_part else md
        if not dest.exists():
            broken.append(f"{target}: no such file")
            continue
        try:
            dest.relative_to(ROOT)
        except ValueError:
            broken.append(f"{target}: outside the repository")
            continue
        if fragment and dest.suffix == ".md" and unquote(fragment).lower() not in anchors(dest):
            broken.append(f"{target}: no heading with anchor #{fragment} in {dest.relative_to(ROOT)}")
    assert not broken, f"{md.relative_to(ROOT)}:\n" + "\n".join(broken)


def test_readme_and_docs_are_checked():
    names = {str(p.relative_to(ROOT)) for p in markdown_files()}
    assert {"README.md", "docs/equations.md", "docs/metrics.md", "docs/tuning.md", "docs/montecarlo.md"} <= names
