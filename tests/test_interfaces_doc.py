"""docs/interfaces.md cannot drift from the code: every call signature it quotes in backticks,
``name(arg, arg (shape), *, key=default, ...)``, names a real function or class, and the
arguments it names exist in the code's signature, in the code's order, on the right side of
the keyword-only ``*``, with the defaults it gives.

The parser reads the document's own conventions: ``(shape)`` after an argument, ``...`` for
arguments left out, ``"a"/"b"`` listing the accepted values with the default first, a default
that is a description (``window=seconds or "auto"``) left unchecked, ``.method(...)`` for a
method of the last class quoted in the same table cell.
"""

from __future__ import annotations

import ast
import importlib
import inspect
import math
import pkgutil
import re
from pathlib import Path

import pytest

import torchmap

DOC = Path(__file__).resolve().parents[1] / "docs" / "interfaces.md"

# Quoted calls that are contracts of something a caller passes in (not a torchmap name).
PROTOCOLS = {
    "fit",  # the Refinement's fit callback: pipeline.run.fit_with_checkpoints bound to a run
    "refine",  # Refinement.refine, a protocol method of the objects sources return
    "load",  # Source.load, a field holding each source's loader
    "lap",  # RunContext.lap, a _StageClock instance
    "callback",
    "solver",  # a SOLVERS entry: solver(Problem) -> Solution
    "plot_x",  # the form of every pipeline.figures function
    "check",  # Source.check, a field holding each source's file-system checks
}

_CALL = re.compile(r"^(\.?[A-Za-z_][\w.]*)\((.*)\)(\s*->.*)?$", re.S)


def _split_top(text: str, sep: str = ",") -> list[str]:
    """``text`` split at ``sep`` outside brackets and quotes."""
    parts, depth, quote, cur = [], 0, None, []
    for ch in text:
        if quote:
            cur.append(ch)
            if ch == quote:
                quote = None
            continue
        if ch in "\"'":
            quote = ch
        elif ch in "([{":
            depth += 1
        elif ch in ")]}":
            depth -= 1
        elif ch == sep and depth == 0:
            parts.append("".join(cur).strip())
            cur = []
            continue
        cur.append(ch)
    parts.append("".join(cur).strip())
    return [p for p in parts if p]


def _balanced_call(span: str) -> tuple[str, str] | None:
    """(name, argument text) of a backticked ``name(...)`` span whose first parenthesis closes
    where the call ends (the return annotation aside), else None."""
    m = _CALL.match(span.strip())
    if not m:
        return None
    name = m.group(1)
    rest = span.strip()[len(name):]
    depth = 0
    for i, ch in enumerate(rest):
        depth += ch == "("
        depth -= ch == ")"
        if depth == 0:
            tail = rest[i + 1:].strip()
            if tail and not tail.startswith("->"):
                return None
            return name, rest[1:i]
    return None


class Quoted:
    """One argument of a quoted signature."""

    def __init__(self, token: str) -> None:
        self.token = token
        m = re.match(r"^(\*{0,2})([A-Za-z_]\w*)", token)
        self.star = token == "*"
        self.ellipsis = token.startswith("...") or token == "…"
        self.name = m.group(2) if m and not self.star else None
        self.default_text = None
        if self.name is not None:
            after = token[m.end():].lstrip()
            if after.startswith("="):
                self.default_text = after[1:].strip()


def _default_value(text: str):
    """The literal a quoted default stands for, or a sentinel when it is a description."""
    if not text or text == "...":
        return _UNCHECKED
    first = _split_top(text, "/")[0] if not text.startswith("(") else text
    try:
        return ast.literal_eval(first)
    except (ValueError, SyntaxError):
        return _UNCHECKED


_UNCHECKED = object()


def _same(a, b) -> bool:
    if isinstance(a, float) or isinstance(b, float):
        try:
            return math.isclose(float(a), float(b), rel_tol=1e-12, abs_tol=0.0)
        except (TypeError, ValueError):
            return False
    if isinstance(a, (tuple, list)) and isinstance(b, (tuple, list)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b


def _index() -> dict[str, list]:
    """Every public name defined in a torchmap module -> [(module name, object)]."""
    out: dict[str, list] = {}
    for info in pkgutil.walk_packages(torchmap.__path__, "torchmap."):
        if info.name.endswith("__main__"):
            continue
        mod = importlib.import_module(info.name)
        for attr, obj in vars(mod).items():
            if attr.startswith("_") or not callable(obj):
                continue
            if getattr(obj, "__module__", None) != info.name:
                continue
            out.setdefault(attr, []).append((info.name, obj))
    return out


def _quoted_calls():
    """(line number, table cell's module names, name, argument text, class context) of every
    quoted call in the document."""
    calls = []
    for lineno, line in enumerate(DOC.read_text().splitlines(), 1):
        cells = [c.strip() for c in line.split("|")] if line.startswith("|") else [line]
        row_modules = re.findall(r"`([a-z_]+(?:\.[a-z_]+)*)`", cells[1]) if len(cells) > 2 else []
        last_class = None  # a row's methods belong to the last class quoted before them in the row
        for cell in cells:
            for span in re.findall(r"`([^`]+)`", cell):
                got = _balanced_call(span)
                if got is None:
                    continue
                name, args = got
                if name.startswith("torch.") or name.startswith("python"):
                    continue
                if name == "__call__":
                    name = ".__call__"
                calls.append((lineno, tuple(row_modules), name, args, last_class))
                parts = name.lstrip(".").split(".")
                if not name.startswith(".") and parts[-1][:1].isupper():
                    last_class = name  # Grid(...)
                elif not name.startswith(".") and len(parts) > 1 and parts[-2][:1].isupper():
                    last_class = ".".join(parts[:-1])  # SimTruth.labels(...): SimTruth's methods follow
                returned = re.search(r"->\s*([A-Z]\w*)\(", span)
                if returned:
                    last_class = returned.group(1)  # fit_follower(...) -> FollowerFit(...): its methods follow
    return calls


def _resolve(index, row_modules, name, last_class):
    """The object ``name`` quotes, or a string saying why it cannot be found."""
    if name.startswith("."):
        if last_class is None:
            return f"method {name} with no class before it in its cell"
        owner = _resolve(index, row_modules, last_class, None)
        if isinstance(owner, str):
            return owner
        return getattr(owner, name[1:], f"{last_class} has no {name[1:]}")
    parts = name.split(".")
    # a full dotted path from the package: pipeline.run.run_source
    for cut in range(len(parts) - 1, 0, -1):
        try:
            obj = importlib.import_module("torchmap." + ".".join(parts[:cut]))
        except ImportError:
            continue
        for p in parts[cut:]:
            obj = getattr(obj, p, None)
        if obj is not None:
            return obj
    head, tail = parts[0], parts[1:]
    candidates = index.get(head, [])
    if not candidates and tail:  # a module suffix: hmm.ScaledEmission, tf.TransformTree
        candidates = [(m, o) for m, o in index.get(tail[0], []) if m.split(".")[-1] == head]
        tail = tail[1:]
    if not candidates:
        return f"no torchmap name {head!r}"
    if len(candidates) > 1 and row_modules:
        near = [(m, o) for m, o in candidates
                if any(m == "torchmap." + r or m.startswith("torchmap." + r + ".") for r in row_modules)]
        candidates = near or candidates
    obj = candidates[0][1]
    for p in tail:
        obj = getattr(obj, p, None)
        if obj is None:
            return f"{name}: no attribute {p!r}"
    return obj


def _problems(obj, args_text: str) -> list[str]:
    try:
        sig = inspect.signature(obj)
    except (TypeError, ValueError):
        return []  # a builtin without a signature: nothing to compare
    params = list(sig.parameters.values())
    names = [p.name for p in params]
    has_var_kw = any(p.kind is p.VAR_KEYWORD for p in params)
    quoted = [Quoted(t) for t in _split_top(args_text)]
    problems, last_pos, after_star = [], -1, False
    for q in quoted:
        if q.star:
            after_star = True
            continue
        if q.ellipsis or q.name is None:
            continue
        if q.token.startswith("**") or q.token.startswith("*"):
            if not any(p.kind in (p.VAR_KEYWORD, p.VAR_POSITIONAL) for p in params):
                problems.append(f"{q.token}: the code takes no variadic arguments")
            continue
        if q.name not in names:
            if not has_var_kw:
                problems.append(f"argument {q.name!r} is not in the code's {names}")
            continue
        pos = names.index(q.name)
        if pos < last_pos:
            problems.append(f"argument {q.name!r} is out of the code's order {names}")
        last_pos = pos
        p = params[pos]
        if after_star and p.kind is not p.KEYWORD_ONLY:
            problems.append(f"argument {q.name!r} is quoted keyword-only, the code has it positional")
        if not after_star and p.kind is p.KEYWORD_ONLY and "*" in [x.token for x in quoted]:
            problems.append(f"argument {q.name!r} is quoted before '*', the code has it keyword-only")
        if q.default_text is not None:
            want = _default_value(q.default_text)
            if want is _UNCHECKED:
                continue
            if p.default is p.empty:
                problems.append(f"argument {q.name!r}: quoted default {q.default_text}, the code has none")
            elif not _same(p.default, want):
                problems.append(f"argument {q.name!r}: quoted default {q.default_text}, the code's is {p.default!r}")
    return problems


def test_the_parser_reads_the_documents_conventions():
    assert _split_top('a (K,2), b="x,y", *, c=(1, 2)') == ["a (K,2)", 'b="x,y"', "*", "c=(1, 2)"]
    assert _balanced_call("f(a, b) -> (c, d)") == ("f", "a, b")
    assert _balanced_call("f(a) and g(b)") is None
    assert _default_value('"entry"/"chord"') == "entry"
    assert _default_value("seconds or \"auto\"") is _UNCHECKED

    def f(a, b=2.0, *, c="x"):
        pass

    assert _problems(f, "a, b=2.0, *, c=\"x\"") == []
    assert len(_problems(f, "a, *, b=2.0")) == 1  # b is not keyword-only
    assert len(_problems(f, "a, b=3.0")) == 1  # wrong default
    assert len(_problems(f, "b, a")) == 1  # wrong order
    assert len(_problems(f, "a, d")) == 1  # no such argument


def test_every_signature_quoted_in_the_interfaces_doc_matches_the_code():
    index = _index()
    calls = _quoted_calls()
    assert len(calls) > 60, "the parser found too few quoted calls: has the document's form changed?"
    failures, checked = [], 0
    for lineno, row_modules, name, args, last_class in calls:
        if name.lstrip(".").split(".")[-1] in PROTOCOLS:
            continue
        obj = _resolve(index, row_modules, name, last_class)
        if isinstance(obj, str):
            failures.append(f"docs/interfaces.md:{lineno}: {name}(...): {obj}")
            continue
        checked += 1
        failures += [f"docs/interfaces.md:{lineno}: {name}(...): {p}" for p in _problems(obj, args)]
    assert not failures, "\n".join(failures)
    assert checked > 60


def test_the_interfaces_doc_points_inside_the_repository():
    text = DOC.read_text()
    assert "../" not in text, "docs/interfaces.md refers to a file outside the repository"
    for path in re.findall(r"`((?:torchmap|tests|scripts|benchmarks|docs)/[\w/.\-]+\.(?:py|c|md|toml))`", text):
        assert (DOC.parents[1] / path).exists(), f"docs/interfaces.md names {path}, which does not exist"


if __name__ == "__main__":
    pytest.main([__file__, "-q"])
