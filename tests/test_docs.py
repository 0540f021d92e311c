"""The repository's documents match the code: every citation of docs/method.md names a section
that exists, and docs/formats.md lists every catalogue column and flag bit of bsm_ml.catalog."""

import re
from pathlib import Path

import pytest

from bsm_ml.catalog import COLUMNS, FLAGS, TRUTH_COLUMNS

ROOT = Path(__file__).resolve().parents[1]
CITING = ("bsm_ml", "benchmarks", "training", "tests", "models")
SUFFIXES = {".py", ".md", ".yaml", ".sh"}

#: "docs/method.md 3", "docs/method.md section 4.5", "docs/method.md sections 5 and 11",
#: "docs/method.md 7-8", "docs/method.md 1, 5, 6" (a citation may run over a line break).
CITATION = re.compile(r"docs/method\.md[\s#]+(?:sections?[\s#]+)?"
                      r"(\d+(?:\.\d+)?(?:\s*(?:,|and|-)\s*\d+(?:\.\d+)?)*)")


def method_sections() -> set[str]:
    text = (ROOT / "docs" / "method.md").read_text()
    return set(re.findall(r"^#{2,3} (\d+(?:\.\d+)?)\.? ", text, flags=re.M))


def citations():
    for top in CITING:
        for path in sorted((ROOT / top).rglob("*")):
            if path.suffix in SUFFIXES and path.is_file():
                for match in CITATION.finditer(path.read_text(errors="replace")):
                    for number in re.findall(r"\d+(?:\.\d+)?", match.group(1)):
                        yield path.relative_to(ROOT), number


def test_method_has_the_twelve_sections():
    assert {str(n) for n in range(1, 13)} <= method_sections()


def test_every_method_citation_resolves():
    sections = method_sections()
    found = list(citations())
    assert len(found) > 100  # the docstrings cite the method throughout
    missing = sorted({(str(path), n) for path, n in found if n not in sections})
    assert not missing, f"citations of sections docs/method.md does not have: {missing}"


@pytest.mark.parametrize("name", [*COLUMNS, *TRUTH_COLUMNS, *FLAGS])
def test_formats_lists_every_column_and_flag(name):
    text = (ROOT / "docs" / "formats.md").read_text()
    assert f"`{name}`" in text, f"docs/formats.md does not list {name}"


def test_every_cited_figure_file_exists():
    """Images and docs/figures paths named in the README and docs/*.md exist."""
    missing = []
    for doc in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")),
                *sorted((ROOT / "models").glob("*.md"))]:
        text = doc.read_text()
        for target in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text):
            if not (doc.parent / target).exists():
                missing.append(f"{doc.name}: {target}")
        for target in re.findall(r"docs/figures/[\w./-]+\.(?:png|csv|json|txt|md|yaml)", text):
            if not (ROOT / target).exists():
                missing.append(f"{doc.name}: {target}")
    assert not missing, missing


def test_every_named_repository_file_exists():
    """Paths of the repository's own files named in the README, docs/*.md, the model cards and
    the changelog exist (tests, modules, benchmarks, training scripts)."""
    pattern = re.compile(r"(?:tests/test_\w+\.py|benchmarks/\w+\.(?:py|md)|"
                         r"training/[\w/]+\.(?:py|sh|yaml)|bsm_ml/[\w/]+\.py)")  # NAME: placeholder
    missing = []
    for doc in [ROOT / "README.md", ROOT / "CHANGELOG.md", *sorted((ROOT / "docs").glob("*.md")),
                *sorted((ROOT / "models").glob("*.md"))]:
        missing += [f"{doc.name}: {p}" for p in set(pattern.findall(doc.read_text()))
                    if not (ROOT / p).exists() and "NAME" not in p]
    assert not missing, sorted(missing)
