"""docs/design.md: every "design.md section N" cited in the repository exists there.

The code and the README cite the design document by section number ("docs/design.md section 3",
"docs/design.md section 3.6"); ``docs/design.md`` keeps the numbers of the design notes the code
was written against. This test reads every tracked text file and fails on a citation of a
section the document does not have.
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "design.md"
CITATION = re.compile(r"DESIGN\.md(?:\s+section)?\s+(\d+(?:\.\d+)?)", re.IGNORECASE)


def _sections() -> set[str]:
    heads = re.findall(r"^#{2,3} (\d+(?:\.\d+)?)[. ]", DOC.read_text(), flags=re.MULTILINE)
    return set(heads)


def _tracked_text_files() -> list[Path]:
    out = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True)
    exts = {".py", ".md", ".toml", ".txt", ".cfg"}
    return [ROOT / f for f in out.stdout.split() if Path(f).suffix in exts and (ROOT / f).is_file()]


def test_design_doc_has_the_cited_section_numbers() -> None:
    sections = _sections()
    assert {"1", "2", "3", "4", "5", "6", "7"} <= sections
    assert {"3.5", "3.6", "3.8"} <= sections  # corrected row, sound sectors, verification


def test_every_citation_points_at_an_existing_section() -> None:
    sections = _sections()
    bad = []
    n_citations = 0
    for path in _tracked_text_files():
        for lineno, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
            for m in CITATION.finditer(line):
                n_citations += 1
                if m.group(1) not in sections:
                    bad.append(f"{path.relative_to(ROOT)}:{lineno}: section {m.group(1)}")
    assert n_citations > 20  # the scan sees the code's citations (37 when this test was written)
    assert not bad, "citations of missing sections:\n" + "\n".join(bad)


def test_citation_pattern() -> None:
    cases = {
        "(docs/design.md section 3)": "3",
        "docs/design.md section 3.6": "3.6",
        "(docs/design.md 3)": "3",
        "docs/design.md: 69 s": None,
    }
    for text, want in cases.items():
        m = CITATION.search(text)
        assert (m.group(1) if m else None) == want, text


_CODE_PATH = re.compile(r"`((?:gym_nntrack/|agents/|tests/|benchmarks/)?[\w/]+\.py)`")


def test_code_paths_cited_in_the_docs_exist() -> None:
    """Every ``*.py`` path the design doc and the README name exists (relative to the repository
    or to ``gym_nntrack/``), so a module move cannot leave the docs pointing at nothing."""
    bad = []
    for doc in (DOC, ROOT / "README.md"):
        for path in _CODE_PATH.findall(doc.read_text()):
            if not ((ROOT / path).is_file() or (ROOT / "gym_nntrack" / path).is_file()):
                bad.append(f"{doc.name}: {path}")
    assert not bad, "cited files that do not exist:\n" + "\n".join(bad)


def test_code_path_pattern_sees_moved_modules() -> None:
    assert _CODE_PATH.findall("`certify/lmi.py` and `gym_nntrack/model/plant.py`") == [
        "certify/lmi.py",
        "gym_nntrack/model/plant.py",
    ]
