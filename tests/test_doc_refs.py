"""Every document the code, the docs and the tests cite is in the repository, and every cited section exists.

A reference is `docs/NAME.EXT` (the file must exist) or `docs/design.md §N` / `design §N` /
`design.md section N` (docs/design.md must have a `## N.` heading). Documents that were never part of the
repository (an upper-case design or style page at the root) must not be cited at all.
"""

import re
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DOC = re.compile(r"docs/([A-Za-z0-9_]+\.[a-z]+)")
SECTION = re.compile(r"design(?:\.md)? ((?:(?:§|section )\d+(?:, )?)+)")
ROOT_DOCS = re.compile(r"\b(?:DESIGN|STYLE)\.md\b")
TEXT_SUFFIXES = (".py", ".md", ".toml", ".txt", ".cfg", ".yml", ".yaml")


def tracked_text_files() -> list[Path]:
    """The repository's files as git knows them (the worktree's, uncommitted ones included), text only."""
    out = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard"], cwd=REPO,
                         capture_output=True, text=True, check=True).stdout.split()
    paths = [REPO / rel for rel in out]
    return [p for p in paths if p.is_file() and (p.suffix in TEXT_SUFFIXES or p.name == "Makefile")]


def references(files: list[Path]) -> tuple[list[str], list[str], list[str]]:
    """(missing documents, missing sections, citations of root-level documents), each as 'file:line: what'."""
    headings = {m.group(1) for m in re.finditer(r"^## (\d+)\.", (REPO / "docs/design.md").read_text(), re.M)}
    missing_docs, missing_sections, root_docs = [], [], []
    for path in files:
        try:
            text = path.read_text()
        except UnicodeDecodeError:
            continue
        for n, line in enumerate(text.splitlines(), 1):
            where = f"{path.relative_to(REPO) if path.is_relative_to(REPO) else path}:{n}"
            missing_docs += [f"{where}: docs/{m}" for m in DOC.findall(line) if not (REPO / "docs" / m).is_file()]
            for group in SECTION.findall(line):
                cited = re.findall(r"(?:§|section )(\d+)", group)
                missing_sections += [f"{where}: §{s}" for s in cited if s not in headings]
            root_docs += [f"{where}: {m}" for m in ROOT_DOCS.findall(line)]
    return missing_docs, missing_sections, root_docs


def test_cited_documents_and_sections_exist():
    files = [p for p in tracked_text_files() if p != Path(__file__).resolve()]  # this file's examples are broken
    missing_docs, missing_sections, root_docs = references(files)
    assert missing_docs == []
    assert missing_sections == []
    assert root_docs == []


def test_the_check_finds_broken_references(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text('"""See docs/nowhere.md and docs/design.md §2, §99; design §42; design.md section 43."""\n'
                   '# as ' + "STYLE" + ".md says\n")
    missing_docs, missing_sections, root_docs = references([bad])
    assert [r.split(": ", 1)[1] for r in missing_docs] == ["docs/nowhere.md"]
    assert [r.split(": ", 1)[1] for r in missing_sections] == ["§99", "§42", "§43"]
    assert len(root_docs) == 1
