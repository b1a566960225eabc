"""The repository does not point outside itself: no references to papers by a private
numbering, to notes or paths that are not in it, or to issue numbers. The method, its
sources and its departures are described in docs/METHOD.md, which is what to cite."""

from __future__ import annotations

import re
from pathlib import Path

from harness import tracked_files

ROOT = Path(__file__).resolve().parents[1]
OUTSIDE = re.compile(
    r"seed paper|seed 00\d|METHOD-NOTES|shared/(?:seeds|data|reference)|/work/|\bissues? \d+\b",
    re.IGNORECASE,
)
#: Text files of these kinds are searched, wherever git tracks them.
SUFFIXES = {".py", ".md", ".json", ".js", ".mjs", ".gd", ".cs", ".yaml", ".yml", ".toml", ".txt"}
THIS = Path(__file__).relative_to(ROOT).as_posix()


def _tracked() -> list[str]:
    return tracked_files(ROOT, SUFFIXES, THIS)


def test_nothing_points_outside_the_repository() -> None:
    files = _tracked()
    assert len(files) > 100, "git ls-files found too little"
    hits = []
    for rel in files:
        path = ROOT / rel
        if not path.is_file():
            continue
        for i, line in enumerate(path.read_text(encoding="utf-8", errors="replace").split("\n")):
            if OUTSIDE.search(line):
                hits.append(f"{rel}:{i + 1}: {line.strip()[:100]}")
    assert not hits, "references outside the repository:\n" + "\n".join(hits)


def test_the_method_document_cites_both_papers_by_authors_and_title() -> None:
    text = " ".join((ROOT / "docs" / "METHOD.md").read_text(encoding="utf-8").split())
    assert "Furukawa et al." in text
    assert "Voice Animator: Automatic Lip-Synching in Limited Animation by Audio" in text
    assert "Loh and S. S. Shaharuddin" in text
    assert (
        "Accuracy Performance and Potentiality of Real-Time Avatar Lip Sync Animation in "
        "Different Languages" in text
    )
    core = ROOT / "service" / "lipstream" / "core"
    named = {d for f in core.glob("*.py") for d in re.findall(r"\bD\d+\b", f.read_text())}
    described = set(re.findall(r"\| (D\d+) \|", text))
    assert named and named == described, (named, described)
