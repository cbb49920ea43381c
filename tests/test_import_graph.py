"""The package's import graph: no module imports another that (through module-level imports)
imports it back. In-function imports are left out of the graph on purpose — they are the lazy loads
of heavy modules (numba, scipy, matplotlib, pydantic-backed readers) that keep ``import ofdr`` and
the CLI's start-up light, or the one edge that breaks a cycle — and each one says why: a
``# lazy: <reason>`` comment on its line, or on the line above it (a comment line above a run of
consecutive imports covers the run)."""

from __future__ import annotations

import ast
from collections import Counter
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"


def _module_graph() -> dict[str, set[str]]:
    mods = {}
    for f in SRC.rglob("*.py"):
        name = ".".join(f.relative_to(SRC).with_suffix("").parts).removesuffix(".__init__")
        mods[name] = f
    graph: dict[str, set[str]] = {}
    for name, f in mods.items():
        deps: set[str] = set()
        for node in ast.parse(f.read_text()).body:  # module level only; `if TYPE_CHECKING:` is an If
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                deps.add(node.module)
                deps.update(f"{node.module}.{a.name}" for a in node.names)
            elif isinstance(node, ast.Import):
                deps.update(a.name for a in node.names)
        graph[name] = {d for d in deps if d in mods and d != name}
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_module_level_import_cycles():
    graph = _module_graph()
    assert len(graph) > 60 and "ofdr.cli.parser" in graph  # the walk found the package
    assert _cycles(graph) == []


def test_the_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


# ----------------------------------------------------------------------------- in-function imports
#: Files whose in-function ``ofdr`` imports are not all marked yet: the branch that brought in the
#: rule (issue 23, item 3) left them alone. Move their imports to module level or mark them, then take
#: the file off this list; the test below fails for a listed file that has nothing left to mark.
#: (``python tests/test_import_graph.py`` prints the counts.)
UNMARKED_ALLOWED: frozenset[str] = frozenset()  # files allowed unmarked ones for a while (none now)


def _is_ofdr_import(node: ast.stmt) -> bool:
    if isinstance(node, ast.ImportFrom):
        return node.level > 0 or (node.module or "").split(".")[0] == "ofdr"
    return isinstance(node, ast.Import) and any(a.name.split(".")[0] == "ofdr" for a in node.names)


def in_function_imports(text: str) -> list[tuple[int, str, bool]]:
    """The ``ofdr`` imports inside functions of one module's source: (line, statement, marked).

    Marked: ``# lazy:`` on one of the statement's lines, or on the comment line just above it or
    above the run of imports it belongs to (on consecutive lines, no blank line or comment between)."""
    lines = text.splitlines()
    out: list[tuple[int, str, bool]] = []

    def body_imports(body: list[ast.stmt]) -> None:
        run_start, prev_end = 0, -1  # the current run of imports on consecutive lines: first, last line
        for node in body:
            if not isinstance(node, ast.Import | ast.ImportFrom):
                prev_end = -1
                continue
            if node.lineno != prev_end + 1:
                run_start = node.lineno
            prev_end = node.end_lineno or node.lineno
            if _is_ofdr_import(node):
                own = lines[node.lineno - 1: node.end_lineno]
                above = {lines[i - 2].strip() for i in (node.lineno, run_start) if i >= 2}
                marked = any("# lazy:" in line for line in own) or any(a.startswith("# lazy:") for a in above)
                out.append((node.lineno, ast.unparse(node), marked))

    def walk(node: ast.AST, in_function: bool) -> None:
        for field in ("body", "orelse", "finalbody", "handlers"):
            block = getattr(node, field, None)
            if in_function and isinstance(block, list) and block and isinstance(block[0], ast.stmt):
                body_imports(block)
        for child in ast.iter_child_nodes(node):
            walk(child, in_function or isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef))

    walk(ast.parse(text), False)
    return out


def import_counts() -> dict[str, tuple[int, int]]:
    """Per file of ``src/`` (relative to it): (in-function ofdr imports, unmarked ones)."""
    counts: dict[str, tuple[int, int]] = {}
    for f in sorted(SRC.rglob("*.py")):
        found = in_function_imports(f.read_text())
        if found:
            counts[f.relative_to(SRC).as_posix()] = (len(found), sum(not m for _, _, m in found))
    return counts


def test_every_in_function_import_says_why():
    """An in-function import hides an edge of the import graph, so it needs a reason: a heavy
    dependency kept off a light path (``# lazy: scipy (start-up of import ofdr)``) or a cycle it
    breaks (``# lazy: breaks the cycle planner -> compiled -> planner``). Anything else belongs at
    module level."""
    counts = import_counts()
    assert "ofdr/cli/plan.py" in counts  # the walk found the package's lazy imports
    bad = Counter({f: u for f, (_, u) in counts.items() if u and f not in UNMARKED_ALLOWED})
    where = [f"{f}:{line}: {stmt}" for f in sorted(bad)
             for line, stmt, marked in in_function_imports((SRC / f).read_text()) if not marked]
    assert not bad, ("in-function imports without a `# lazy: <reason>` (move them to module level, or "
                     "say why they are lazy): " + ", ".join(f"{f}: {n}" for f, n in sorted(bad.items()))
                     + "\n" + "\n".join(where))
    done = sorted(f for f in UNMARKED_ALLOWED if counts.get(f, (0, 0))[1] == 0)
    assert not done, f"every in-function import of these is marked: take them off UNMARKED_ALLOWED: {done}"


def test_the_import_marker_check_reads_runs_and_trailing_comments():
    text = (
        "import ofdr\n"
        "def f():\n"
        "    from ofdr import a  # lazy: scipy\n"
        "    # lazy: matplotlib\n"
        "    from ofdr import b\n"
        "    import numpy\n"
        "    from ofdr import (\n"
        "        c,\n"
        "    )\n"
        "    x = 1\n"
        "    from ofdr import d\n"
        "    if x:\n"
        "        from ofdr import e\n"
        "    import json\n"
    )
    assert [(line, m) for line, _, m in in_function_imports(text)] == [
        (3, True), (5, True), (7, True), (11, False), (13, False)]


if __name__ == "__main__":  # the counts: python tests/test_import_graph.py
    counts = import_counts()
    total, unmarked = sum(n for n, _ in counts.values()), sum(u for _, u in counts.values())
    print(f"in-function ofdr imports: {total}, marked {total - unmarked}, unmarked {unmarked}")
    for f, (n, u) in counts.items():
        allowed = " (allowed)" if f in UNMARKED_ALLOWED else ""
        print(f"  {f}: {n}" + (f", {u} unmarked{allowed}" if u else ""))
