"""The docs the code cites exist: every "§x" of a method note has its section in docs/method.md, and every
``docs/<name>.md`` mentioned is in the repository."""
from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CITING = ["backbone", "heads", "mast3r_sfm_dpp", "examples", "tests", "docs", "README.md"]
SECTION = re.compile(r"§(\d+(?:\.\d+)?)")
CITATION = re.compile(r"(\S*) §(\d+(?:\.\d+)?)|^§(\d+(?:\.\d+)?)")
OTHER_DOCUMENTS = {"paper", "Doppelgangers++", "README", "ARCHITECTURE.md"}
"""Words before a "§" that points into another document (the paper, the reference set's own notes)."""
DOCS_PATH = re.compile(r"(?<![\w/])docs/([\w-]+\.md)")
"""A path into this repository's docs/ (``shared/docs/...`` is the workspace's, outside it)."""


def _lines():
    """``(path, line number, line)`` of every Python and Markdown file that may cite the docs."""
    for name in CITING:
        paths = [REPO / name] if name.endswith(".md") else sorted((REPO / name).rglob("*"))
        for path in paths:
            if path.suffix in (".py", ".md") and path.is_file():
                for number, line in enumerate(path.read_text().splitlines(), 1):
                    yield path, number, line


def _sections() -> set[str]:
    """Section numbers of docs/method.md's headings (a heading '§4.1-§4.2' holds both)."""
    headings = [line for line in (REPO / "docs" / "method.md").read_text().splitlines() if line.startswith("#")]
    return {number for line in headings for number in SECTION.findall(line.split(" ", 2)[1])}


def test_every_cited_method_note_has_its_section():
    sections, cited = _sections(), {}
    for path, number, line in _lines():
        if line.startswith("#") and path.name == "method.md":
            continue
        for before, section, first in CITATION.findall(line):
            if before.strip("(`'\"").rsplit("/", 1)[-1] not in OTHER_DOCUMENTS:
                cited.setdefault(section or first, []).append(f"{path.relative_to(REPO)}:{number}")
    assert len(cited) > 10  # the walk found the citations
    missing = {s: places for s, places in cited.items() if s not in sections}
    assert not missing, f"cited without a section in docs/method.md: {missing}"


def test_every_mentioned_document_of_docs_exists():
    missing = [f"{path.relative_to(REPO)}:{number}: docs/{name}" for path, number, line in _lines()
               for name in DOCS_PATH.findall(line) if not (REPO / "docs" / name).is_file()]
    assert not missing, missing
