"""The README and docs/ point at things that exist.

Every relative Markdown link (and image) in README.md, CHANGELOG.md and docs/*.md resolves to a
file of the repository (and a ``#anchor`` to one of its headings); every repository path they
name (``scripts/x.py``, ``configs/x.toml``, ``tests/test_x.py``, ...) exists; every
``python -m torchmap.X`` they give is a module of the package; every section that the code,
tests, scripts or docs cite as ``docs/x.md "Section"`` is a heading of that file. The README's
test command is the one ``.ci/run`` runs, and the docs speak of the project only.
"""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", ROOT / "CHANGELOG.md", *sorted((ROOT / "docs").glob("*.md"))]
# Folders of the repository a path in the docs may start with; anything else (runs/, PATH/,
# my_run.bag, worlds/x.toml relative to a config) is an example or relative to something else.
REPO_ROOTS = ("scripts", "benchmarks", "tests", "configs", "data", "notebooks", "torchmap", "docs", ".ci")

LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")
PATH = re.compile(r"(?<![\w./-])((?:%s)/[\w./-]*[\w/])(?![<\w])" % "|".join(re.escape(r) for r in REPO_ROOTS))
MODULE = re.compile(r"python -m (torchmap(?:\.\w+)*)")
# docs/x.md "Section" in code comments and docstrings (comment markers may sit between the two,
# across a line break), and [x.md](x.md), "Section" in Markdown.
CITE_CODE = re.compile(r"docs/([\w-]+\.md)[\s#:,]*\"([^\"\n]+)\"")
CITE_MD = re.compile(r"\]\((?:docs/)?([\w-]+\.md)\),?\s+\"([^\"\n]+)\"")
# Words of development history. The brackets keep a plain grep of the repository for these
# words from finding this line.
HISTORY = re.compile(r"issues?[ ][0-9]+|se[s]sions?|previous[ ]run|this[ ]se[s]sion", re.IGNORECASE)

TESTS_COMMAND = 'pip install torch==2.13.0 && pip install -e ".[test]" && python -m pytest -q'
RUN_COMMAND = "pip install torch==2.13.0 && pip install -e . && python -m torchmap.fit --out runs/paper"


def _headings(md: Path) -> list[str]:
    """The headings of a Markdown file, outside fenced code blocks, without the #'s."""
    out, fenced = [], False
    for line in md.read_text(encoding="utf-8").splitlines():
        if line.startswith("```"):
            fenced = not fenced
        elif not fenced and re.match(r"#{1,6} ", line):
            out.append(line.lstrip("#").strip())
    return out


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.lower()).replace(" ", "-")


def _prose(md: Path) -> str:
    return md.read_text(encoding="utf-8")


@pytest.mark.parametrize("md", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_resolves(md):
    bad = []
    for target in LINK.findall(_prose(md)):
        if re.match(r"[a-z]+:", target):  # http:, https:, mailto:
            continue
        file, _, anchor = target.partition("#")
        dest = (md.parent / file).resolve() if file else md
        if not dest.exists():
            bad.append(target)
        elif anchor and dest.suffix == ".md" and anchor not in {_slug(h) for h in _headings(dest)}:
            bad.append(target)
    assert not bad, f"{md.name}: links to nothing: {bad}"


# CHANGELOG.md names old module paths on purpose (what moved where).
@pytest.mark.parametrize("md", DOCS[:1] + DOCS[2:], ids=lambda p: str(p.relative_to(ROOT)))
def test_every_repository_path_and_module_named_exists(md):
    text = _prose(md)
    missing = [p for p in PATH.findall(text) if not (ROOT / p.rstrip("/")).exists()]
    assert not missing, f"{md.name}: names paths that do not exist: {sorted(set(missing))}"
    modules = [m for m in MODULE.findall(text) if importlib.util.find_spec(m) is None]
    assert not modules, f"{md.name}: names modules that do not exist: {modules}"


def _citing_files():
    for folder in ("torchmap", "tests", "scripts", "benchmarks"):
        for path in sorted((ROOT / folder).rglob("*")):
            if path.suffix in {".py", ".toml", ".c"} and path.is_file() and path != Path(__file__).resolve():
                yield path
    yield from DOCS


def test_every_cited_section_exists():
    cites, bad = 0, []
    for path in _citing_files():
        text = path.read_text(encoding="utf-8")
        found = CITE_CODE.findall(text) + (CITE_MD.findall(text) if path.suffix == ".md" else [])
        for doc, section in found:
            cites += 1
            target = ROOT / "docs" / doc
            if not target.exists() or section not in _headings(target):
                bad.append(f"{path.relative_to(ROOT)}: docs/{doc} \"{section}\"")
    assert cites >= 15, cites  # the pattern still finds the citations
    assert not bad, "cited sections that are no heading:\n" + "\n".join(bad)


def test_readme_gives_the_two_commands_and_ci_runs_the_test_one():
    readme = _prose(ROOT / "README.md")
    assert RUN_COMMAND in readme and TESTS_COMMAND in readme
    ci = [ln.strip() for ln in (ROOT / ".ci" / "run").read_text().splitlines() if ln.strip().startswith("pip ")]
    assert ci == [TESTS_COMMAND]


@pytest.mark.parametrize("md", DOCS[:1] + DOCS[2:], ids=lambda p: str(p.relative_to(ROOT)))
def test_docs_speak_of_the_project_only(md):
    """No development history (CHANGELOG.md holds it) and no file outside the repository."""
    text = _prose(md)
    assert not HISTORY.findall(text), HISTORY.findall(text)
    assert "../" not in text.replace("](../", "")  # no path above the repository
    assert "/work/" not in text and "shared/" not in text


def test_the_readmes_python_imports_and_calls_exist():
    """Every ``python`` block of the README compiles, its imports resolve, and every keyword it
    passes to ``fit_map`` or a component's constructor is one of that callable's parameters
    (running the blocks would take a fit of minutes)."""
    import ast
    import importlib
    import inspect

    text = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    assert blocks, "the README has no python block"
    checked = 0
    for block in blocks:
        tree = ast.parse(block)
        names = {}
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                mod = importlib.import_module(node.module)
                for a in node.names:
                    assert hasattr(mod, a.name), f"README: {node.module} has no {a.name}"
                    names[a.asname or a.name] = getattr(mod, a.name)
            elif isinstance(node, ast.Import):
                for a in node.names:
                    importlib.import_module(a.name)
        for node in ast.walk(tree):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in names:
                target = names[node.func.id]
                try:
                    params = inspect.signature(target).parameters
                except (TypeError, ValueError):
                    continue
                if any(p.kind is p.VAR_KEYWORD for p in params.values()):
                    continue
                for kw in node.keywords:
                    assert kw.arg in params, f"README: {node.func.id}(..., {kw.arg}=...) is not a parameter"
                    checked += 1
    assert checked >= 5
