"""The docs name only what exists: every repository path that README.md, results/README.md and docs/*.md name,
under the folders that hold code and docs, and every relative link they make, is a file or folder of the
repository. Generated outputs (runs/, a report's --out folder) and paths outside the repository are not checked."""
import re

import pytest

from conftest import ROOT

PAGES = [ROOT / "README.md", ROOT / "results" / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
FOLDERS = ("benchmarks", "scripts", "tests", "aeq_utils", "aeq_repro", "theory", "docs")
# a path under one of FOLDERS, not preceded by a word character or a path separator (runs/x/docs/... is no path
# of the repository); it ends before a space, a quote, a bracket or a backtick
NAMED = re.compile(rf"(?<![\w/.-])((?:{'|'.join(FOLDERS)})/[\w./*-]*[\w*/])")
LINK = re.compile(r"\]\(([^)#\s]*(?:\.\w+|/))(?:#[^)]*)?\)")  # a target with a file's extension, or a folder


def named_paths(page):
    text = page.read_text()
    for path in NAMED.findall(text):
        yield path.split("::")[0], ROOT
    for target in LINK.findall(text):
        if not re.match(r"[a-z]+:", target):  # not https:, mailto:
            yield target, page.parent


def exists(path, base):
    return any(base.glob(path)) if "*" in path else (base / path).exists()


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_path_a_page_names_exists(page):
    missing = sorted({path for path, base in named_paths(page) if not exists(path, base)})
    assert not missing, f"{page.relative_to(ROOT)} names what the repository lacks: {missing}"


def test_the_check_finds_a_missing_file(tmp_path):
    page = tmp_path / "page.md"
    page.write_text("See `benchmarks/evaluation.py` beside docs/speed.md, [x](nowhere.md#a), E[Z](F0) and "
                    "runs/NAME/docs/a.txt; [out](https://example.org/docs/x.md) is outside.")
    found = {path for path, base in named_paths(page) if not exists(path, base)}
    assert found == {"benchmarks/evaluation.py", "nowhere.md"}
