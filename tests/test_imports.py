"""The package's import rules (docs/design.md §7), read from the source with `ast`, so nothing is imported.

Every `import` counts, the ones inside functions too: a lazy import hides a dependency from the import time,
not from the design. A package `__init__` is a module of its own (`worldpilot.eval`); `from pkg import name`
points at the submodule `pkg.name` when there is one, else at the package.

The rules: only `train/` imports `worldpilot.train`; what `serve/` loads reaches neither `train/` nor `sim/`;
`eval/` uses `serve/` only as a client of a server; `train/` reaches nothing of `sim/` (the grounding set is made
by `worldpilot grounding-set` and read as data); the runtime (`runtime/`: policy, broker, prior plan) reaches
none of `train/`, `sim/`, `eval/`, `serve/` and `experiments/`; nothing outside `experiments/` imports it (the
demo and the study are built on the library, never the other way round); no two files import each other,
directly or round a circle.
"""

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SERVE_CLIENT = ("worldpilot.serve.client",)  # what eval/ may import from serve/
RUNTIME_NEVER = ("train", "sim", "eval", "serve", "experiments")  # what runtime/ never reaches


def module_files(root: Path, package: str = "worldpilot") -> dict[str, Path]:
    """Dotted module name -> file, for every .py under root/package."""
    out = {}
    for path in sorted((root / package).rglob("*.py")):
        parts = path.relative_to(root).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def import_graph(root: Path, package: str = "worldpilot") -> dict[str, set[str]]:
    """Module -> the package's modules it imports (anywhere in the file)."""
    files = module_files(root, package)
    graph = {}
    for name, path in files.items():
        targets = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:  # relative: from the module's package, one level up per extra dot
                    here = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
                    here = here[:len(here) - node.level + 1]
                    base = ".".join(here + ([base] if base else []))
                targets |= {f"{base}.{a.name}" if f"{base}.{a.name}" in files else base for a in node.names}
        graph[name] = {t for t in targets if t in files and t != name}
    return graph


def reachable(graph: dict[str, set[str]], start: str) -> set[str]:
    seen, todo = set(), [start]
    while todo:
        for t in graph.get(todo.pop(), ()):
            if t not in seen:
                seen.add(t)
                todo.append(t)
    return seen


def in_package(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


def rule_violations(graph: dict[str, set[str]]) -> list[str]:
    out = []
    for mod, targets in sorted(graph.items()):
        if not in_package(mod, "worldpilot.train"):
            out += [f"{mod} imports {t} (only worldpilot.train imports the trainer's package)"
                    for t in sorted(targets) if in_package(t, "worldpilot.train")]
        if in_package(mod, "worldpilot.serve"):
            out += [f"{mod} reaches {t} (the server loads neither training nor the simulator)"
                    for t in sorted(reachable(graph, mod))
                    if in_package(t, "worldpilot.train") or in_package(t, "worldpilot.sim")]
        if in_package(mod, "worldpilot.train"):
            out += [f"{mod} reaches {t} (training reads what the simulator made as data: it renders nothing)"
                    for t in sorted(reachable(graph, mod)) if in_package(t, "worldpilot.sim")]
        if in_package(mod, "worldpilot.runtime"):
            out += [f"{mod} reaches {t} (the runtime is loaded by eval and serve alike: it reaches no "
                    f"{t.split('.')[1]}/)" for t in sorted(reachable(graph, mod))
                    if any(in_package(t, f"worldpilot.{p}") for p in RUNTIME_NEVER)]
        if not in_package(mod, "worldpilot.experiments"):
            out += [f"{mod} imports {t} (the library never imports the experiments built on it)"
                    for t in sorted(targets) if in_package(t, "worldpilot.experiments")]
        if in_package(mod, "worldpilot.eval"):
            out += [f"{mod} imports {t} (evaluation uses serve/ only as a client: {list(SERVE_CLIENT)})"
                    for t in sorted(targets) if in_package(t, "worldpilot.serve") and t not in SERVE_CLIENT]
    return out


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index, low, stack, on_stack, found = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(found)


# ---- the repository ----------------------------------------------------------------------------------------------


def test_the_graph_is_read():
    graph = import_graph(REPO)
    assert "worldpilot.eval.rollout" in graph["worldpilot.eval.suite"]  # a top-level import
    assert "worldpilot.runtime.policy" in graph["worldpilot.serve.server"]  # an import inside a function
    assert "worldpilot.msgpack_numpy" in graph["worldpilot.serve.client"]  # from a package import a module


def test_import_rules_hold():
    assert rule_violations(import_graph(REPO)) == []


def test_no_import_circles():
    assert cycles(import_graph(REPO)) == []


# ---- the checks can fail ------------------------------------------------------------------------------------------


def _tree(root: Path, files: dict[str, str]) -> Path:
    for rel, text in files.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return root


def test_checks_report_broken_rules_and_circles(tmp_path):
    root = _tree(tmp_path, {
        "worldpilot/__init__.py": "",
        "worldpilot/runtime/policy.py": "def f():\n    from worldpilot.train.checkpoint import load\n",
        "worldpilot/train/__init__.py": "",
        "worldpilot/train/checkpoint.py": "from worldpilot.runtime.policy import f\n",
        "worldpilot/train/encoder.py": "def g():\n    from worldpilot.sim import grounding\n",
        "worldpilot/sim/grounding.py": "",
        "worldpilot/serve/__init__.py": "",
        "worldpilot/serve/server.py": "import worldpilot.runtime.policy\n",
        "worldpilot/serve/client.py": "",
        "worldpilot/serve/broker.py": "from . import client\n",
        "worldpilot/sim/__init__.py": "",
        "worldpilot/eval/__init__.py": "",
        "worldpilot/eval/rollout.py": "from worldpilot.serve import broker, client\nfrom .report import x\n",
        "worldpilot/eval/report.py": "from worldpilot.eval.rollout import y\nfrom worldpilot import sim\n",
        "worldpilot/runtime/broker.py": "from worldpilot.eval import report\n",
        "worldpilot/experiments/__init__.py": "",
        "worldpilot/experiments/demo.py": "from worldpilot.runtime import broker\n",
        "worldpilot/data/reader.py": "from worldpilot.experiments.demo import x\n",
    })
    graph = import_graph(root)
    assert graph["worldpilot.serve.broker"] == {"worldpilot.serve.client"}  # relative import resolved
    assert graph["worldpilot.eval.report"] == {"worldpilot.eval.rollout", "worldpilot.sim"}
    found = rule_violations(graph)
    assert any(v.startswith("worldpilot.runtime.policy imports worldpilot.train.checkpoint") for v in found)
    assert any(v.startswith("worldpilot.serve.server reaches worldpilot.train.checkpoint") for v in found)
    assert any(v.startswith("worldpilot.eval.rollout imports worldpilot.serve.broker") for v in found)
    assert not any(v.startswith("worldpilot.eval.rollout imports worldpilot.serve.client") for v in found)  # allowed
    assert any(v.startswith("worldpilot.runtime.broker reaches worldpilot.eval.report") for v in found)
    assert any(v.startswith("worldpilot.train.encoder reaches worldpilot.sim.grounding") for v in found)
    assert any(v.startswith("worldpilot.runtime.broker reaches worldpilot.sim") for v in found)  # through eval
    assert any(v.startswith("worldpilot.data.reader imports worldpilot.experiments.demo") for v in found)
    assert not any(v.startswith("worldpilot.experiments.demo imports") for v in found)  # allowed
    assert cycles(graph) == [["worldpilot.eval.report", "worldpilot.eval.rollout"],
                             ["worldpilot.runtime.policy", "worldpilot.train.checkpoint"]]


def test_every_atomic_write_goes_through_fileio():
    """One atomic-write helper (fileio.atomic_write, atomic_dir): no other module moves a file into place itself."""
    root = REPO / "worldpilot"
    moves = []
    for p in sorted(root.rglob("*.py")):
        if p.name == "fileio.py":
            continue
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr in (
                    "replace", "rename") and ast.unparse(node.func.value) in ("os", "tmp", "path"):
                moves.append(f"{p.relative_to(REPO)}:{node.lineno}")
    assert moves == []


def test_the_data_package_is_split_by_what_each_file_is():
    """layout / reader / writer / video (and the writer's merge step): each under 300 lines, and the reader and the
    writer never import each other (both build on the layout)."""
    data = REPO / "worldpilot" / "data"
    for name in ("layout", "reader", "writer", "video", "consolidate"):
        assert len((data / f"{name}.py").read_text().splitlines()) < 300, name
    graph = import_graph(REPO)
    assert "worldpilot.data.writer" not in reachable(graph, "worldpilot.data.reader")
    assert "worldpilot.data.reader" not in reachable(graph, "worldpilot.data.writer")
    assert not (data / "dataset.py").exists() and not (data / "lerobot_format.py").exists()


def test_the_package_root_holds_at_most_eight_modules():
    """Each module lives with the part that owns it; the root keeps only what every part shares."""
    root = sorted(p.name for p in (REPO / "worldpilot").glob("*.py"))
    assert len(root) <= 8, f"worldpilot/ holds {len(root)} modules ({root}): move each to the package that owns it"
