"""The package's shape (docs/architecture.md), read from the source with `ast` alone (no
import, well under a second): imports between jaxscan's modules go one way (no cycle, a
function-level import included), no module uses another module's underscore name, and no
module grows past `MAX_LINES` unless the allow-list below says why."""

import ast
import functools
import pathlib

PACKAGE = pathlib.Path(__file__).resolve().parent.parent / "jaxscan"
MAX_LINES = 900
# Modules allowed past MAX_LINES, each with a comment naming the work that will split it.
# None now: the last two, observer and rosbag, were split (issue 20).
OVER_MAX: set[str] = set()


def _modules() -> dict[str, ast.Module]:
    return {path.stem: ast.parse(path.read_text(), str(path)) for path in PACKAGE.glob("*.py")}


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _imports(tree: ast.Module, modules) -> tuple[set[str], list[tuple[str, str]]]:
    """The jaxscan modules `tree` imports (anywhere in it) and the (module, name) pairs of
    the other modules' names it uses: `from jaxscan.m import name`, or `alias.name` of a
    module imported as `alias`. The package's own underscore modules (`_files`, `_cache`,
    ...) are shared helpers: importing one is an edge, not a private use."""
    edges, used, aliases = set(), [], {}
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            parts = node.module.split(".")
            if parts[0] != "jaxscan":
                continue
            if len(parts) == 1:  # from jaxscan import module [as alias]
                for alias in node.names:
                    if alias.name in modules:
                        edges.add(alias.name)
                        aliases[alias.asname or alias.name] = alias.name
            else:  # from jaxscan.module import name
                edges.add(parts[1])
                used.extend((parts[1], alias.name) for alias in node.names)
        elif isinstance(node, ast.Import):
            for alias in node.names:
                parts = alias.name.split(".")
                if parts[0] == "jaxscan" and len(parts) > 1:
                    edges.add(parts[1])
                    if alias.asname:
                        aliases[alias.asname] = parts[1]
    for node in ast.walk(tree):
        if (
            isinstance(node, ast.Attribute)
            and isinstance(node.value, ast.Name)
            and node.value.id in aliases
        ):
            used.append((aliases[node.value.id], node.attr))
    return edges, used


@functools.cache  # parsed once for all the tests (about 0.4 s)
def _graph():
    modules = _modules()
    graph, private = {}, []
    for name, tree in modules.items():
        edges, used = _imports(tree, modules)
        graph[name] = edges - {name}
        private += [(name, module, attr) for module, attr in used if _private(attr)]
    return modules, graph, private


def _cycle(graph) -> list[str] | None:
    """One import cycle (a list of modules, first == last), or None."""
    state = {}  # 1: on the current path, 2: done

    def visit(node, path):
        state[node] = 1
        for target in sorted(graph.get(node, ())):
            if state.get(target) == 1:
                return path[path.index(target) :] + [target]
            if target not in state:
                found = visit(target, path + [target])
                if found:
                    return found
        state[node] = 2
        return None

    for start in sorted(graph):
        if start not in state:
            found = visit(start, [start])
            if found:
                return found
    return None


def test_no_import_cycle():
    # The package's __init__ is the users' facade: it imports the public modules, and is
    # left out of the graph (a module's `from jaxscan import __version__` is no edge).
    _, graph, _ = _graph()
    graph = {name: edges - {"__init__"} for name, edges in graph.items() if name != "__init__"}
    assert _cycle(graph) is None, f"import cycle: {' -> '.join(_cycle(graph))}"


def test_no_private_name_across_modules():
    _, _, private = _graph()
    assert not private, "underscore names used by another module (make them public): " + ", ".join(
        f"{user} uses {owner}.{name}" for user, owner, name in sorted(set(private))
    )


def test_module_size():
    sizes = {path.stem: len(path.read_text().splitlines()) for path in PACKAGE.glob("*.py")}
    over = {name: n for name, n in sizes.items() if n > MAX_LINES and name not in OVER_MAX}
    assert not over, f"modules over {MAX_LINES} lines: {over}"


def test_checks_see_what_they_check():
    """The checks above would fail on what they forbid: a cycle and a private import."""
    tree = ast.parse("from jaxscan.b import _x\nfrom jaxscan import c as cc\ncc._y\n")
    edges, used = _imports(tree, {"b": None, "c": None})
    assert edges == {"b", "c"} and set(used) == {("b", "_x"), ("c", "_y")}
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None
    assert not _private("__version__") and _private("_x")
