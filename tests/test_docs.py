"""Every reference to the model's documentation resolves inside the repository: the file
is ``docs/model.md``, and each section a reference names ("Plant", "Fallback", ...) is one
of its headings."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
# A section name may wrap onto the next line of a comment or docstring.
REFERENCE = re.compile(r'docs/model\.md,? ?"([A-Za-z][A-Za-z0-9 \n#-]*)"')


def _tracked_text_files() -> list[Path]:
    listed = subprocess.run(
        ["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout.split()
    suffixes = {".py", ".toml", ".md", ".json5", ".service", ".sh", ".txt"}
    return [ROOT / name for name in listed if Path(name).suffix in suffixes]


def _headings() -> list[str]:
    text = (ROOT / "docs" / "model.md").read_text()
    return [line.lstrip("#").strip().lower() for line in text.splitlines() if line.startswith("#")]


def test_every_section_a_reference_names_is_a_heading_of_docs_model_md() -> None:
    headings = _headings()
    missing: list[str] = []
    for path in _tracked_text_files():
        for found in REFERENCE.findall(path.read_text(errors="replace")):
            section = re.sub(r"\s*\n\s*#?\s*", " ", found).strip()
            if not any(heading.startswith(section.lower()) for heading in headings):
                missing.append(f"{path.relative_to(ROOT)}: {section!r}")
    assert not missing, missing


def test_no_reference_points_outside_the_repository() -> None:
    outside = [
        str(path.relative_to(ROOT))
        for path in _tracked_text_files()
        if path.name != "model.md"
        and re.search(r"(?<!docs/)MODEL\.md", path.read_text(errors="replace"))
    ]
    assert not outside, outside


LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")


def _slug(heading: str) -> str:
    """GitHub's anchor of a Markdown heading."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def _anchors(path: Path) -> set[str]:
    return {
        _slug(line.lstrip("#"))
        for line in path.read_text().splitlines()
        if re.match(r"#{1,6} ", line)
    }


def test_every_relative_link_in_the_documentation_resolves() -> None:
    """README.md, ARCHITECTURE.md and docs/*.md: each relative link names a file of the
    repository, and each #anchor a heading of the file it points into."""
    pages = [ROOT / "README.md", ROOT / "ARCHITECTURE.md", *sorted((ROOT / "docs").glob("*.md"))]
    broken: list[str] = []
    for page in pages:
        for target in LINK.findall(page.read_text()):
            if re.match(r"[a-z]+:", target):
                continue  # a URL
            path_part, _, anchor = target.partition("#")
            into = page if not path_part else (page.parent / path_part).resolve()
            if not into.exists():
                broken.append(f"{page.relative_to(ROOT)}: {target} (no such file)")
            elif anchor and into.suffix == ".md" and anchor not in _anchors(into):
                broken.append(f"{page.relative_to(ROOT)}: {target} (no such heading)")
    assert not broken, "\n".join(broken)
