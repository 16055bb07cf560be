"""The package's import graph, read with ``ast`` (nothing is imported): no circles, the layering of
DESIGN §2 (``rewards`` never imports ``envs`` or models, ``envs`` never imports models), and every
function-local import of the project's own modules says why it is local (a ``# why`` comment)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE_DIRS = {  # pyproject's [tool.setuptools.package-dir]
    "coworld_rl": ROOT / "coworld_rl",
    "coworld_rl.envs": ROOT / "envs",
    "coworld_rl.rewards": ROOT / "rewards",
    "coworld_rl.pretrain": ROOT / "pretrain",
}
WHY = "# why"
"""The comment a function-local project import carries on its line (or the line above): the reason,
an optional dependency or start-up time, that keeps it out of the module's top."""


def modules() -> dict[str, Path]:
    """Module name -> file, for every module of the package."""
    out: dict[str, Path] = {}
    for pkg, folder in PACKAGE_DIRS.items():
        for path in sorted(folder.rglob("*.py")):
            rel = path.relative_to(folder).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            name = ".".join([pkg, *parts])
            if pkg == "coworld_rl" and parts and f"coworld_rl.{parts[0]}" in PACKAGE_DIRS:
                continue  # a mapped sub-package never lives under coworld_rl/ itself
            out[name] = path
    return out


def _resolve(name: str, known: dict[str, Path]) -> str | None:
    """The longest known module that ``name`` (a module or ``module.attribute``) starts with."""
    while name:
        if name in known:
            return name
        name = name.rpartition(".")[0]
    return None


def _absolute(node: ast.ImportFrom, module: str, is_pkg: bool) -> str:
    if not node.level:
        return node.module or ""
    base = module.split(".") if is_pkg else module.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def imports(known: dict[str, Path]) -> list[tuple[str, str, bool, int, str]]:
    """``(importer, imported, local, line, source line)`` per import of a project module. ``local``:
    inside a function (module-level ``if TYPE_CHECKING:`` blocks are not imports at run time)."""
    edges = []
    for mod, path in known.items():
        text = path.read_text()
        lines = text.splitlines()
        tree = ast.parse(text, str(path))
        is_pkg = path.name == "__init__.py"

        def visit(node: ast.AST, in_func: bool, mod=mod, lines=lines, is_pkg=is_pkg) -> None:
            for child in ast.iter_child_nodes(node):
                if isinstance(child, ast.If) and "TYPE_CHECKING" in ast.unparse(child.test):
                    continue
                func = in_func or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
                targets: list[str] = []
                if isinstance(child, ast.Import):
                    targets = [a.name for a in child.names]
                elif isinstance(child, ast.ImportFrom):
                    base = _absolute(child, mod, is_pkg)
                    targets = [f"{base}.{a.name}" for a in child.names]
                for t in targets:
                    dep = _resolve(t, known)
                    if dep is not None and dep != mod:
                        edges.append((mod, dep, in_func, child.lineno, lines[child.lineno - 1]))
                visit(child, func)

        visit(tree, False)
    return edges


def _has_why(path: Path, line: int) -> bool:
    """A ``# why`` comment on the import's line, or above it over a run of import lines."""
    lines = path.read_text().splitlines()
    if WHY in lines[line - 1]:
        return True
    i = line - 2
    while i >= 0:
        text = lines[i].strip()
        if text.startswith(WHY):
            return True
        if not text.startswith(("from ", "import ", "#")):
            return False
        i -= 1
    return False


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One circle of ``graph`` as ``[a, b, ..., a]``, or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def dfs(n: str) -> list[str] | None:
        state[n] = 1
        stack.append(n)
        for m in sorted(graph.get(n, ())):
            if state.get(m) == 1:
                return stack[stack.index(m) :] + [m]
            if m not in state:
                found = dfs(m)
                if found:
                    return found
        stack.pop()
        state[n] = 2
        return None

    for n in sorted(graph):
        if n not in state:
            found = dfs(n)
            if found:
                return found
    return None


def _graph(edges, local: bool | None = None) -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {}
    for a, b, is_local, _, _ in edges:
        if local is None or is_local == local:
            graph.setdefault(a, set()).add(b)
    return graph


def test_the_graph_sees_the_package():
    known = modules()
    assert "coworld_rl.envs.planning" in known and "coworld_rl.rewards.scorer" in known
    assert "coworld_rl.rl.policy" in known and "coworld_rl.pretrain.stage3" in known
    pairs = {(a, b) for a, b, *_ in imports(known)}
    assert ("coworld_rl.rl.policy", "coworld_rl.models.hmef") in pairs  # a module-level import
    assert ("coworld_rl.cli", "coworld_rl.checkpoint") in pairs  # a function-local one
    # the finder itself finds a circle when there is one
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": {"c"}}) is None


def test_no_import_circle_between_modules():
    """Module-level and function-local imports together: no module reaches itself."""
    cycle = find_cycle(_graph(imports(modules())))
    assert cycle is None, "import circle: " + " -> ".join(cycle)


def test_layering():
    """``rewards`` imports neither ``envs`` nor models; ``envs`` never imports models (DESIGN §2)."""
    bad = []
    for a, b, _, line, src in imports(modules()):
        if a.startswith("coworld_rl.rewards") and (
            b.startswith("coworld_rl.envs") or b.startswith("coworld_rl.models")
        ):
            bad.append(f"{a}:{line}: {src.strip()}")
        if a.startswith("coworld_rl.envs") and b.startswith(
            ("coworld_rl.models", "coworld_rl.rl", "coworld_rl.pretrain")
        ):
            bad.append(f"{a}:{line}: {src.strip()}")
    assert not bad, "layering broken:\n" + "\n".join(bad)


def test_function_local_project_imports_say_why():
    """A function-local import of a project module is kept only for an optional dependency or start-up
    time, and says so in a ``# why`` comment on its line or the line above."""
    known = modules()
    missing = [
        f"{known[a].relative_to(ROOT)}:{line}: {src.strip()}"
        for a, _, local, line, src in imports(known)
        if local and not _has_why(known[a], line)
    ]
    assert not missing, f"{len(missing)} function-local project imports without a `{WHY}` reason:\n" + "\n".join(
        missing
    )
