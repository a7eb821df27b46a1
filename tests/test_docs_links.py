"""Every relative link and ``#anchor`` in the project's Markdown resolves, as GitHub renders it."""

from __future__ import annotations

import re
import unicodedata
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]
DOCS = sorted(
    {
        ROOT / "README.md",
        ROOT / "BENCHMARKS.md",
        *(ROOT / "docs").glob("*.md"),
        *(ROOT / "benchmarks/logs").glob("*.md"),
    }
)

FENCE = re.compile(r"^\s{0,3}(```|~~~)")
HEADING = re.compile(r"^\s{0,3}(#{1,6})\s+(.*?)\s*#*\s*$")
# [text](target) and ![alt](target), the target up to the first space (a title may follow) or ")".
INLINE_LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(\s*<?([^)\s>]*)>?(?:\s+\"[^\"]*\")?\s*\)")
REFERENCE_DEF = re.compile(r"^\s{0,3}\[[^\]]+\]:\s*<?(\S+?)>?(?:\s|$)")
HTML_LINK = re.compile(r"<(?:a|img)\s[^>]*?(?:href|src)=\"([^\"]+)\"", re.IGNORECASE)
HTML_ANCHOR = re.compile(r"<a\s[^>]*?(?:id|name)=\"([^\"]+)\"", re.IGNORECASE)
INLINE_CODE = re.compile(r"(`+)(.+?)\1")


def prose_lines(text: str) -> list[str]:
    """The lines outside fenced code blocks, each with its inline code spans blanked."""
    lines, fenced = [], False
    for line in text.splitlines():
        if FENCE.match(line):
            fenced = not fenced
            continue
        if not fenced:
            lines.append(INLINE_CODE.sub(lambda m: " " * len(m.group(0)), line))
    return lines


def heading_text(markdown: str) -> str:
    """A heading's rendered text: code spans keep their content, links their text, emphasis goes."""
    text = INLINE_CODE.sub(lambda m: m.group(2).strip(), markdown)
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", text)
    text = re.sub(r"<[^>]+>", "", text)
    return re.sub(r"(\*\*|__|\*|_(?=\W)|(?<=\W)_)", "", text)


def github_slug(heading: str) -> str:
    """GitHub's anchor for a heading: lowercased, punctuation dropped (``-`` and ``_`` kept), spaces to ``-``."""
    kept = "".join(c for c in heading.strip().lower() if c in " -_" or unicodedata.category(c)[0] in "LNM")
    return kept.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    """Every ``#anchor`` GitHub gives ``path``: its headings' slugs (repeats get ``-1``, ``-2``...) and
    its HTML ``id``/``name`` anchors."""
    text = path.read_text(encoding="utf-8")
    found, seen = set(HTML_ANCHOR.findall(text)), {}
    lines, fenced = [], False
    for line in text.splitlines():
        if FENCE.match(line):
            fenced = not fenced
        elif not fenced:
            lines.append(line)
    for line in lines:
        match = HEADING.match(line)
        if match:
            slug = github_slug(heading_text(match.group(2)))
            count = seen.get(slug, 0)
            seen[slug] = count + 1
            found.add(slug if count == 0 else f"{slug}-{count}")
    return found


def relative_links(path: Path) -> list[str]:
    """The targets of ``path``'s links and images that point into the repository (no scheme)."""
    targets = []
    for line in prose_lines(path.read_text(encoding="utf-8")):
        for pattern in (INLINE_LINK, REFERENCE_DEF, HTML_LINK):
            targets += pattern.findall(line)
    return [t for t in targets if t and not re.match(r"^[a-z][a-z0-9+.-]*:", t, re.IGNORECASE)]


def broken_links(path: Path) -> list[str]:
    """``target: why`` for each relative link of ``path`` whose file or ``#anchor`` does not exist."""
    broken = []
    for target in relative_links(path):
        file_part, _, anchor = target.partition("#")
        destination = (path.parent / file_part).resolve() if file_part else path
        if not destination.exists():
            shown = destination.relative_to(ROOT) if ROOT in destination.parents else destination
            broken.append(f"{target}: no file {shown}")
        elif anchor and destination.suffix == ".md" and anchor not in anchors(destination):
            broken.append(f"{target}: no heading or anchor #{anchor} in {destination.relative_to(ROOT)}")
    return broken


def test_github_slugs_of_the_project_headings():
    assert github_slug(heading_text("E1 `narrow`, seed 4 (complete; `narrow` complete)")) == (
        "e1-narrow-seed-4-complete-narrow-complete"
    )
    assert github_slug(heading_text("E1's claims, one verdict each (seeds 0-4)")) == (
        "e1s-claims-one-verdict-each-seeds-0-4"
    )
    assert github_slug(heading_text("E2: low-dimensional push-v3 to ~3000 epochs (complete)")) == (
        "e2-low-dimensional-push-v3-to-3000-epochs-complete"
    )
    assert github_slug(heading_text("The main demo: FDP `prop>vision` vs DP-DiT")) == (
        "the-main-demo-fdp-propvision-vs-dp-dit"
    )
    assert github_slug(heading_text("**Bold** and [a link](x.md) a_b")) == "bold-and-a-link-a_b"


def test_the_checker_finds_a_broken_file_and_a_broken_anchor(tmp_path, monkeypatch):
    monkeypatch.setattr(f"{__name__}.ROOT", tmp_path)
    (tmp_path / "other.md").write_text("# Other page\n\n## Twice\n\n## Twice\n")
    page = tmp_path / "page.md"
    page.write_text(
        "# Page\n\n## A section: `code` (here)\n\n"
        "[ok](other.md#other-page) [ok](other.md#twice-1) [ok](#a-section-code-here) [web](https://x.org/y)\n"
        "[gone](missing.md) [bad](other.md#nowhere) [bad](#twice)\n"
        "`[in code](missing-too.md)`\n\n```\n[fenced](missing-three.md)\n# not a heading\n```\n"
    )
    assert broken_links(page) == [
        "missing.md: no file missing.md",
        "other.md#nowhere: no heading or anchor #nowhere in other.md",
        "#twice: no heading or anchor #twice in page.md",
    ]


@pytest.mark.parametrize("path", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_and_anchor_resolves(path):
    assert broken_links(path) == []
