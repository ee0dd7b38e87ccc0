"""References from the code to the docs point inside the repository (issue 16 item 8): every
``docs/NAME.md`` the source, tests, benchmarks and examples name exists, and every section they
cite as ``docs/NAME.md, "Heading"`` is a heading of that file."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCES = sorted([*ROOT.joinpath("planner").rglob("*.py"), *ROOT.joinpath("tests").rglob("*.py"),
                  *ROOT.joinpath("benchmarks").rglob("*.py"), *ROOT.joinpath("examples").rglob("*.py"),
                  ROOT / "pyproject.toml"])
# docs/NAME.md, optionally followed by ', "Heading"' or ' "Heading"' (the heading may wrap a line,
# and a comment's wrap carries the comment's "# " along)
REF = re.compile(r'docs/([\w-]+\.md)(?:,?\s*(?:#\s*)?(?:section\s+)?"([^"]+)")?')


BOLD = re.compile(r"^\s*(?:[-*] +)?\*\*([^*]+?)\.?\*\*")  # a paragraph's or a list item's bold label


def _headings(doc: Path) -> set[str]:
    """The sections of a page: its headings and the bold labels that open a paragraph or item."""
    lines = doc.read_text(encoding="utf-8").splitlines()
    return ({line.lstrip("#").strip() for line in lines if line.startswith("#")}
            | {m.group(1).strip() for m in map(BOLD.match, lines) if m})


def _references():
    for src in SOURCES:
        if src.name == Path(__file__).name:
            continue
        text = src.read_text(encoding="utf-8")
        for m in REF.finditer(text):
            line = text.count("\n", 0, m.start()) + 1
            heading = None if m.group(2) is None else re.sub(r"\s*\n\s*(#\s*)?", " ", m.group(2)).strip()
            yield f"{src.relative_to(ROOT)}:{line}", m.group(1), heading


REFERENCES = list(_references())


def test_the_code_cites_the_docs():
    # the test looks at something: the domain and architecture pages are cited by name
    names = {name for _, name, _ in REFERENCES}
    assert {"domain.md", "architecture.md", "control-study.md", "benchmarks.md"} <= names


@pytest.mark.parametrize("where, name, heading", REFERENCES, ids=[f"{w} {n}" for w, n, _ in REFERENCES])
def test_a_cited_doc_and_section_exist(where, name, heading):
    doc = ROOT / "docs" / name
    assert doc.exists(), f"{where}: docs/{name} is not in the repository"
    if heading is not None and _looks_like_a_heading(heading):
        # a citation may leave off a heading's tail ("What the MPC does now" for "... (2026-12-17)")
        assert any(h.startswith(heading) for h in _headings(doc)), f"{where}: docs/{name} has no section \"{heading}\""


def _looks_like_a_heading(text: str) -> bool:
    """A quoted heading, not a quoted value: starts with a capital or a quote-worthy word."""
    return bool(text) and (text[0].isupper() or text[0] == "`")


def test_no_reference_to_a_domain_brief_outside_the_repository():
    bare = re.compile(r"(?<![\w/])domain\.md")
    found = [f"{src.relative_to(ROOT)}:{i}" for src in SOURCES if src.name != Path(__file__).name
             for i, line in enumerate(src.read_text(encoding="utf-8").splitlines(), 1) if bare.search(line)]
    assert not found, f"domain.md cited without docs/ (write docs/domain.md and its section): {found}"
