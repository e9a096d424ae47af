"""The package's import cycles, from its source (nothing is imported).

    python bench/import_graph.py [--root DIR] [--under PREFIX ...]

Every ``.py`` file of ``di2_trl/``, ``envs/`` and ``recipes/`` is parsed with :mod:`ast` and named as it
is installed (``envs/queue.py`` is ``di2_trl.envs.queue``, ``recipes/weights.py`` is
``di2_trl.recipes.weights``). An edge goes from a module to every project module it imports anywhere in
its body, imports inside functions and classes included (they run too, only later); imports under
``if TYPE_CHECKING:`` are left out (they never run). ``from a.b import c`` is an edge to ``a.b.c`` when
that is a module, else to ``a.b``; importing ``a.b.c`` is an edge to ``a.b.c`` only, not to its parent
packages. A cycle is a strongly connected component of two or more modules (or a module importing
itself); each is printed with one closed path through it. ``--packages``: the same between folders
(each module counted as its subpackage's). ``--under``: only the cycles that hold a
module whose name starts with one of these prefixes. Exit status 1 when a cycle is printed.
"""

from __future__ import annotations

import argparse
import ast
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "di2_trl"
# source folder -> the package name it installs under (pyproject's package-dir)
FOLDERS = {"di2_trl": "di2_trl", "envs": "di2_trl.envs", "recipes": "di2_trl.recipes"}


def module_files(root: Path = ROOT) -> dict[str, Path]:
    """Installed module name -> its source file, for every ``.py`` under the package's folders."""
    out: dict[str, Path] = {}
    for folder, name in FOLDERS.items():
        base = root / folder
        for path in sorted(base.rglob("*.py")):
            parts = list(path.relative_to(base).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join([name, *parts])] = path
    return out


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imports(tree: ast.AST) -> Iterable[ast.Import | ast.ImportFrom]:
    """Every import statement in ``tree``, at any depth, except those under ``if TYPE_CHECKING:``."""
    stack = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            stack.extend(node.orelse)
            continue
        if isinstance(node, ast.Import | ast.ImportFrom):
            yield node
        stack.extend(ast.iter_child_nodes(node))


def _resolve_from(module: str, is_package: bool, node: ast.ImportFrom) -> str:
    """The absolute module name of ``from <node.module> import ...``, relative imports included."""
    if not node.level:
        return node.module or ""
    base = module.split(".") if is_package else module.split(".")[:-1]
    base = base[:len(base) - (node.level - 1)]
    return ".".join([*base, node.module] if node.module else base)


def import_graph(root: Path = ROOT) -> dict[str, set[str]]:
    """Module -> the project modules it imports (see the module docstring for what counts)."""
    files = module_files(root)
    known = set(files)
    graph: dict[str, set[str]] = {m: set() for m in files}
    for module, path in files.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        is_package = path.name == "__init__.py"
        for node in _imports(tree):
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            else:
                src = _resolve_from(module, is_package, node)
                targets = [f"{src}.{a.name}" if f"{src}.{a.name}" in known else src for a in node.names]
            graph[module] |= {t for t in targets if t in known and t != module} | (
                {module} if module in targets and not is_package else set())
    return graph


def strongly_connected(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's strongly connected components (iterative), each sorted, in a stable order."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    out: list[list[str]] = []
    counter = 0
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph[child]))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                comp = []
                while True:
                    m = stack.pop()
                    on_stack.discard(m)
                    comp.append(m)
                    if m == node:
                        break
                out.append(sorted(comp))
    return sorted(out)


def cycles(graph: dict[str, set[str]], under: Sequence[str] = ()) -> list[list[str]]:
    """The import cycles: components of two or more modules, or a module importing itself; ``under``:
    only those holding a module that starts with one of these prefixes."""
    found = [c for c in strongly_connected(graph) if len(c) > 1 or c[0] in graph[c[0]]]
    if under:
        found = [c for c in found if any(m == p or m.startswith(p + ".") for m in c for p in under)]
    return found


def closed_path(graph: dict[str, set[str]], component: Sequence[str]) -> list[str]:
    """One cycle through the component's first module, as a list that starts and ends with it."""
    members = set(component)
    start = component[0]
    # breadth-first within the component: the shortest way back to the start
    prev: dict[str, str] = {}
    frontier = [start]
    seen = {start}
    while frontier:
        nxt = []
        for node in frontier:
            for child in sorted(graph[node] & members):
                if child == start:
                    back = [node]
                    while back[-1] != start:
                        back.append(prev[back[-1]])
                    return [*reversed(back), start]
                if child not in seen:
                    seen.add(child)
                    prev[child] = node
                    nxt.append(child)
        frontier = nxt
    return [start]


def package_graph(graph: dict[str, set[str]]) -> dict[str, set[str]]:
    """The graph between the project's folders: each module collapsed onto its subpackage (``di2_trl.envs``,
    ``di2_trl.evaluation``, ...); a top-level module (``di2_trl.checkpoint``) stands for itself."""
    packages = {m for m in graph if m.count(".") == 1 and any(o.startswith(m + ".") for o in graph)}

    def owner(m: str) -> str:
        head = ".".join(m.split(".")[:2])
        return head if head in packages else m

    out: dict[str, set[str]] = {}
    for m, deps in graph.items():
        out.setdefault(owner(m), set()).update(owner(d) for d in deps if owner(d) != owner(m))
    return out


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--root", type=Path, default=ROOT, help="the project's root (default: this checkout)")
    p.add_argument("--under", nargs="*", default=[], metavar="PREFIX",
                   help="only cycles through modules of these names (e.g. di2_trl.evaluation di2_trl.envs)")
    p.add_argument("--packages", action="store_true",
                   help="cycles between folders (di2_trl.envs, di2_trl.evaluation, ...) instead of modules")
    args = p.parse_args(argv)
    graph = import_graph(args.root)
    if args.packages:
        graph = package_graph(graph)
    found = cycles(graph, args.under)
    edges = sum(len(v) for v in graph.values())
    what = "packages" if args.packages else "modules"
    print(f"{len(graph)} {what}, {edges} import edges (imports inside functions included), {len(found)} cycle(s)")
    for comp in found:
        print(f"- {len(comp)} {what}: {', '.join(comp)}")
        print("  " + " -> ".join(closed_path(graph, comp)))
    return 1 if found else 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except BrokenPipeError:  # `| head`: the reader left, nothing more to say
        sys.stdout = None  # type: ignore[assignment]
        sys.exit(0)
