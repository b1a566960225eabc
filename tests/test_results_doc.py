"""bench/RESULTS.md's sections are what the repository cites: its contents list names
every section, in order, and every citation of one anywhere in the repository
(``bench/RESULTS.md, "<section name>"``) names a heading that exists, so that renaming
or merging a section cannot leave a docstring pointing at nothing."""

from __future__ import annotations

import re
from pathlib import Path

from harness import tracked_files

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "RESULTS.md"
THIS = Path(__file__).relative_to(ROOT).as_posix()
SUFFIXES = {".py", ".md", ".js", ".mjs", ".gd", ".cs", ".yaml", ".yml", ".toml", ".txt"}
#: A citation of a section: the file, then the section's name in double quotes (after a
#: comma, an opening parenthesis or a space).
CITATION = re.compile(r'RESULTS\.md(?:,\s*|\s*\(\s*|\s+)"([^"]+)"')
#: Other ways of pointing at a section, which cannot be checked: use the quoted name.
UNCHECKABLE = re.compile(r"RESULTS\.md\s*§")
HEADING = re.compile(r"^(#{2,3}) (.+)$", re.MULTILINE)
TOC_ENTRY = re.compile(r"^( *)- \[(.+)\]\(#([^)]*)\)$", re.MULTILINE)


def _flat(text: str) -> str:
    """Lines joined, without their indentation and comment markers, so that a name
    wrapped over two lines of a comment or docstring reads as one."""
    return re.sub(r"[ \t]*\n[ \t]*(?:#:?|//|\*(?= ))?[ \t]*", " ", text)


def _headings() -> list[tuple[int, str]]:
    text = RESULTS.read_text(encoding="utf-8")
    return [(len(m[1]), m[2]) for m in HEADING.finditer(text) if m[2] != "Contents"]


def _anchor(name: str) -> str:
    """The fragment a Markdown renderer gives a heading (GitHub's rule)."""
    s = re.sub(r"[^\w\- ]", "", name.strip().lower().replace("`", ""))
    return s.replace(" ", "-")


def _tracked() -> list[str]:
    return tracked_files(ROOT, SUFFIXES, THIS)


def test_the_contents_list_every_section_in_order() -> None:
    text = RESULTS.read_text(encoding="utf-8")
    toc = text.split("## Contents", 1)[1].split("\n## ", 1)[0]
    entries = [(len(m[1]) // 2 + 2, m[2], m[3]) for m in TOC_ENTRY.finditer(toc)]
    want = [(level, name, _anchor(name)) for level, name in _headings()]
    assert entries == want


def test_every_citation_of_a_section_names_one() -> None:
    names = {name for _, name in _headings()}
    assert len(names) > 20, "bench/RESULTS.md has too few sections"
    cited, bad = 0, []
    for rel in _tracked():
        path = ROOT / rel
        if not path.is_file():
            continue
        text = _flat(path.read_text(encoding="utf-8", errors="replace"))
        for m in CITATION.finditer(text):
            cited += 1
            if m[1] not in names:
                bad.append(f"{rel}: {m[1]!r}")
        bad += [
            f"{rel}: {m[0]!r} (cite the section by its quoted name)"
            for m in UNCHECKABLE.finditer(text)
        ]
    assert cited > 10, "no citations found: has the citation form changed?"
    assert not bad, "citations of sections bench/RESULTS.md does not have:\n" + "\n".join(bad)
