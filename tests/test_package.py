"""The package's top level: every lazy export is the object its module defines, importing the
package (or the recorder) does not import torch, and the import graph has no cycle."""

import ast
import importlib
import importlib.metadata
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import torchmap

NAMES = {"Grid", "RobotSamples", "forward_backward", "OUKernel", "fit_map", "DynamicMap", "smooth_loop",
         "loop_log_odds", "BeamModel", "load_config"}


def test_every_lazy_export_is_its_modules_object():
    assert set(torchmap.__all__) == NAMES and torchmap.__all__ == sorted(torchmap.__all__)
    for name in torchmap.__all__:
        module = importlib.import_module(torchmap._EXPORTS[name])
        obj = getattr(torchmap, name)
        assert obj is getattr(module, name), name
        assert obj.__module__ == module.__name__, name  # defined there, not re-exported from elsewhere
        assert name in module.__all__, name
    namespace: dict = {}
    exec("from torchmap import *", namespace)
    assert NAMES <= set(namespace) and namespace["fit_map"] is torchmap.fit_map
    with pytest.raises(AttributeError, match="has no attribute 'no_such_name'"):
        torchmap.no_such_name  # noqa: B018
    assert torchmap.__version__ == importlib.metadata.version("torchmap")


def test_importing_the_package_and_the_recorder_does_not_import_torch():
    code = ("import sys, torchmap, torchmap.record; "
            "bad = sorted(m for m in ('torch', 'matplotlib') if m in sys.modules); "
            "sys.exit('imported: ' + ', '.join(bad) if bad else 0)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr


_LAYOUT_PROBE = """
import hashlib, os, sys, torchmap, torch
torch.set_num_threads(1)
g = torch.Generator().manual_seed(0)
M = torch.randn(300, 300, dtype=torch.float64, generator=g)
A = torch.randn(100, 28, 13, dtype=torch.float64, generator=g)
def at(t, k):  # a copy whose data starts k elements into a fresh buffer
    buf = torch.zeros(t.numel() + k, dtype=t.dtype); buf[k:] = t.reshape(-1); return buf[k:].view(t.shape)
bits = lambda t: hashlib.sha1(t.contiguous().numpy().tobytes()).hexdigest()
mv = {bits(at(M, k) @ at(M[0], k)) for k in range(8)}
bmm = {bits(at(A, k) @ at(A, k).transpose(1, 2)) for k in range(8)}
print(os.environ.get("MKL_CBWR"), len(mv), len(bmm))
"""


def _probe(**env) -> list[str]:
    base = {k: v for k, v in os.environ.items() if k != "MKL_CBWR"}
    done = subprocess.run([sys.executable, "-c", _LAYOUT_PROBE], capture_output=True, text=True, timeout=120,
                          env={**base, **env})
    assert done.returncode == 0, done.stderr
    return done.stdout.split()


@pytest.mark.skipif(not torch.backends.mkl.is_available(), reason="torch is not built with Intel MKL")
def test_importing_the_package_makes_mkl_products_independent_of_memory_alignment():
    # A fresh process: MKL takes its reproducibility mode at its first call. Without it, the
    # same matrix-vector and batched products of inputs at other alignments round differently.
    mode, n_mv, n_bmm = _probe()
    assert (n_mv, n_bmm) == ("1", "1")  # distinct results over 8 alignments
    assert mode == "AUTO,STRICT"
    assert _probe(MKL_CBWR="COMPATIBLE")[0] == "COMPATIBLE"  # the user's own setting is kept


# --------------------------------------------------------------------------------------
# The import graph: every module imports, and no module imports one that imports it back
# --------------------------------------------------------------------------------------
PACKAGE = Path(torchmap.__file__).resolve().parent


def _modules() -> dict[str, Path]:
    """Every module of the package: dotted name -> file (a package is its __init__.py)."""
    found = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = ("torchmap",) + path.relative_to(PACKAGE).with_suffix("").parts
        found[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return found


def _top_level_imports(tree: ast.Module) -> list[ast.stmt]:
    """The import statements that run when the module is imported: at its top level, in
    module-level if / try blocks, but not inside functions or ``if TYPE_CHECKING:``."""
    out, todo = [], list(tree.body)
    while todo:
        node = todo.pop(0)
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            out.append(node)
        elif isinstance(node, ast.If):
            if not (isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING"):
                todo += node.body + node.orelse
        elif isinstance(node, ast.Try):
            todo += node.body + node.orelse + node.finalbody + [s for h in node.handlers for s in h.body]
    return out


def _import_graph() -> dict[str, set[str]]:
    """module -> the torchmap modules its import runs: each imported module and the packages
    above it that are not the importer's own (importing a.b.c runs a/b/__init__.py first)."""
    modules = _modules()
    graph = {}
    for name, path in modules.items():
        is_package = path.name == "__init__.py"
        edges = set()
        for node in _top_level_imports(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                base = node.module or ""
                if node.level:
                    here = name.split(".") if is_package else name.split(".")[:-1]
                    base = ".".join(here[: len(here) - node.level + 1] + ([base] if base else []))
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
            for target in targets:
                if not target.startswith("torchmap"):
                    continue
                parts = target.split(".")
                for k in range(1, len(parts) + 1):
                    above = ".".join(parts[:k])
                    if above in modules and above != name and not (name + ".").startswith(above + "."):
                        edges.add(above)
        graph[name] = edges
    return graph


def test_the_import_graph_has_no_cycle():
    graph = _import_graph()
    assert {"torchmap.model.hmm", "torchmap.prior.fft", "torchmap.cli.fit", "torchmap.sources"} <= set(graph)
    state: dict[str, int] = {}  # 1 on the path, 2 done

    def visit(node: str, path: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                cycle = path[path.index(nxt):] + [nxt]
                pytest.fail("import cycle: " + " -> ".join(cycle))
            if nxt not in state:
                visit(nxt, path + [nxt])
        state[node] = 2

    for start in sorted(graph):
        if start not in state:
            visit(start, [start])


def test_every_module_imports_in_a_fresh_interpreter():
    names = sorted(n for n in _modules() if not n.endswith("__main__"))
    code = ("import importlib, sys\n"
            f"for name in {names!r}:\n"
            "    importlib.import_module(name)\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stderr
