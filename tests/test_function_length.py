"""No function under `worldpilot/` runs over 60 lines unless its docstring says why (issue 10, docs/design.md §8).

A function's length is counted from its `def` line to its last line, docstring and comments included (decorators
not). A function that reads better in one piece than split (e.g. one loop whose state is shared) says so in its
docstring with the words "stays whole" and the reason. The source is read with `ast`; nothing is imported.
"""

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
MAX_LINES = 60
REASON = "stays whole"  # the phrase a long function's docstring carries, followed by why

ALLOWED: set[str] = set()  # "path:qualname" of a long function exempted for a while, with a comment saying why


def long_functions(source: str, max_lines: int = MAX_LINES) -> list[tuple[str, int, int]]:
    """(qualified name, def line, length in lines) of every function in `source` longer than `max_lines` lines
    whose docstring lacks REASON; methods are named `Class.method`, nested functions `outer.inner`."""
    found = []

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                name = prefix + child.name
                length = child.end_lineno - child.lineno + 1
                if length > max_lines and REASON not in (ast.get_docstring(child) or ""):
                    found.append((name, child.lineno, length))
                visit(child, name + ".")
            elif isinstance(child, ast.ClassDef):
                visit(child, prefix + child.name + ".")
            else:
                visit(child, prefix)

    visit(ast.parse(source), "")
    return found


def _package_long_functions() -> dict[str, tuple[int, int]]:
    """'path:name' -> (def line, length) for every long function without a reason under worldpilot/."""
    out = {}
    for path in sorted((REPO / "worldpilot").rglob("*.py")):
        rel = path.relative_to(REPO).as_posix()
        for name, line, length in long_functions(path.read_text()):
            out[f"{rel}:{name}"] = (line, length)
    return out


def test_no_function_over_60_lines_without_a_reason():
    found = _package_long_functions()
    bad = [f"{key} (line {line}): {length} lines" for key, (line, length) in found.items() if key not in ALLOWED]
    assert not bad, (f"functions over {MAX_LINES} lines: split them, or say in the docstring why it "
                     f"{REASON}:\n  " + "\n  ".join(bad))
    stale = sorted(ALLOWED - set(found))
    assert not stale, f"no longer long (or now carry a reason): remove them from ALLOWED: {stale}"


def test_the_checker_reports_a_long_function():
    body = "".join(f"    x{i} = {i}\n" for i in range(68))
    source = (
        "def long_one():\n    '''No reason given.'''\n" + body
        + "\n\ndef long_with_reason():\n    '''The loop stays whole: its state is shared.'''\n" + body
        + "\n\nclass Box:\n    def method(self):\n" + body.replace("    ", "        ")
        + "\n\ndef short():\n    return 1\n"
    )
    found = long_functions(source)
    assert [(name, length) for name, _, length in found] == [("long_one", 70), ("Box.method", 69)]
    assert found[0][1] == 1
    assert long_functions(source, max_lines=70) == []
