"""The house keeps its shape (issue 26, docs/architecture.md): read every module of torchact/, problems/ and
train/ with ``ast`` (imports inside functions included) and check that the imports form no cycle, that no
core module imports ``problems``, that no ``_private`` name crosses a module boundary inside torchact/, and
that every import goes down the layers below (written once, here; docs/architecture.md shows the same list)."""
from __future__ import annotations

import ast
import os
from functools import lru_cache

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKAGES = ("torchact", "problems", "train")

#: the layers, lowest first: a module imports only from its own layer or a lower one. A name ending in
#: ``*`` is a package and everything in it. The core is every layer below ``problems``.
LAYERS: list[tuple[str, tuple[str, ...]]] = [
    ("format", ("torchact.version", "torchact.model", "torchact.reward", "torchact.types", "torchact.pomdp_file",
                "torchact.pymdp_io", "torchact.joint", "torchact.ckernel", "torchact.feature_kernel")),
    ("efe", ("torchact.efe", "torchact.node_kernel")),
    ("search", ("torchact.action_selection", "torchact.tree", "torchact.evaluators", "torchact.search_base", "torchact.leaf",
                "torchact.paper_search", "torchact.sophisticated", "torchact.search", "torchact.amortised")),
    ("agent", ("torchact.agent", "torchact.explain", "torchact.plan")),
    ("planners", ("torchact.planners", "torchact.uct", "torchact.pomcp")),
    ("problems", ("problems*",)),
    ("run", ("torchact.config", "torchact.flags", "torchact.results", "torchact.workers", "torchact.ray_session", "torchact.run",
             "torchact.sweep", "torchact.monitor", "torchact.viz", "torchact.neuronal")),
    ("front", ("torchact", "torchact.reproduce*", "train*")),
]
CORE = tuple(name for name, _ in LAYERS[:[n for n, _ in LAYERS].index("problems")])
#: a module's top-level ``main()`` is its command line (``python -m torchact.explain``): its imports are the
#: run layer's, so a core module may offer a CLI without the rest of it reaching up
CLI_FUNCTION, CLI_LAYER = "main", "run"


@lru_cache(maxsize=None)
def modules() -> dict[str, str]:
    """``{dotted name: path}`` of every module of :data:`PACKAGES`."""
    out = {}
    for pkg in PACKAGES:
        for dirpath, dirnames, filenames in os.walk(os.path.join(ROOT, pkg)):
            dirnames[:] = sorted(d for d in dirnames if d != "__pycache__")
            for f in sorted(filenames):
                if f.endswith(".py"):
                    rel = os.path.relpath(os.path.join(dirpath, f), ROOT)[:-3].split(os.sep)
                    out[".".join(rel[:-1] if rel[-1] == "__init__" else rel)] = os.path.join(dirpath, f)
    return out


def layer_of(module: str) -> str:
    best, best_len = None, -1
    for layer, members in LAYERS:
        for m in members:
            hit = (module == m[:-1] or module.startswith(m[:-1] + ".")) if m.endswith("*") else module == m
            if hit and len(m) > best_len:
                best, best_len = layer, len(m)
    if best is None:
        raise AssertionError(f"module {module} is in no layer: add it to LAYERS in tests/test_architecture.py "
                             f"and to docs/architecture.md")
    return best


def _known(name: str) -> str | None:
    """The longest prefix of dotted ``name`` that is one of our modules (None: outside the project)."""
    mods = modules()
    while name:
        if name in mods:
            return name
        name = name.rpartition(".")[0]
    return None


class _Import:
    def __init__(self, target: str, names: tuple[str, ...], line: int, in_cli: bool):
        self.target, self.names, self.line, self.in_cli = target, names, line, in_cli


@lru_cache(maxsize=None)
def imports(module: str) -> tuple[_Import, ...]:
    """Every import in ``module`` (at any depth) that reaches one of our modules, resolved to that module."""
    path = modules()[module]
    tree = ast.parse(open(path, encoding="utf-8").read(), path)
    package = module if path.endswith("__init__.py") else module.rpartition(".")[0]
    cli_lines = set()
    for node in tree.body:
        if isinstance(node, ast.FunctionDef) and node.name == CLI_FUNCTION:
            cli_lines.update(n.lineno for n in ast.walk(node) if hasattr(n, "lineno"))
    out = []
    for node in ast.walk(tree):
        in_cli = getattr(node, "lineno", None) in cli_lines
        if isinstance(node, ast.Import):
            for a in node.names:
                t = _known(a.name)
                if t is not None:
                    out.append(_Import(t, (), node.lineno, in_cli))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package
                for _ in range(node.level - 1):
                    base = base.rpartition(".")[0]
                source = f"{base}.{node.module}" if node.module else base
            else:
                source = node.module
            for a in node.names:
                sub = _known(f"{source}.{a.name}")
                if sub == f"{source}.{a.name}":      # ``from pkg import module``
                    out.append(_Import(sub, (), node.lineno, in_cli))
                elif _known(source) is not None:
                    out.append(_Import(_known(source), (a.name,), node.lineno, in_cli))
    return tuple(out)


def graph() -> dict[str, set[str]]:
    return {m: {i.target for i in imports(m) if i.target != m} for m in modules()}


def test_the_scan_sees_the_project():
    """The scan itself: it finds the modules, resolves relative and function-level imports."""
    mods = modules()
    assert {"torchact", "torchact.search", "torchact.run", "problems", "problems.rocksample", "train.data"} <= set(mods)
    g = graph()
    assert "torchact.config" in g["torchact.flags"]               # ``from .config import ...``
    assert "problems" in g["torchact.workers"]                    # ``import problems as problem_registry``
    assert "torchact.agent" in g["torchact.explain"]              # inside ``main()``
    assert {i.target for i in imports("torchact.explain") if i.in_cli} >= {"torchact.flags", "torchact.workers"}


def test_every_module_has_a_layer_and_the_doc_names_it():
    doc = open(os.path.join(ROOT, "docs", "architecture.md"), encoding="utf-8").read()
    for m in modules():
        layer_of(m)
        if m.startswith("torchact.") and m.count(".") == 1:
            name = m.split(".")[1] + ("/" if modules()[m].endswith("__init__.py") else ".py")
            assert f"torchact/{name}" in doc or name.endswith("/") and f"`{name}" in doc, \
                f"docs/architecture.md does not name torchact/{name}"


def test_no_import_cycle():
    g = graph()
    state: dict[str, int] = {}
    stack: list[str] = []
    cycles = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for d in sorted(g[m]):
            if state.get(d) == 1:
                cycles.append(stack[stack.index(d):] + [d])
            elif d not in state:
                visit(d)
        stack.pop()
        state[m] = 2

    for m in sorted(g):
        if m not in state:
            visit(m)
    assert not cycles, "import cycles:\n" + "\n".join(" -> ".join(c) for c in cycles)


def test_the_core_never_imports_problems():
    bad = [f"{m}:{i.line} imports {i.target}" for m in modules() if layer_of(m) in CORE
           for i in imports(m) if not i.in_cli and layer_of(i.target) == "problems"]
    assert not bad, "the core reaches up into problems/:\n" + "\n".join(bad)


def test_no_private_name_crosses_a_module_boundary():
    bad = [f"{m}:{i.line} imports {n} from {i.target}" for m in modules() if m.split(".")[0] == "torchact"
           for i in imports(m) if i.target != m and i.target.split(".")[0] == "torchact"
           for n in i.names if n.startswith("_") and not n.startswith("__")]
    bad += [f"{m} imports the private module {i.target}" for m in modules() for i in imports(m)
            if i.target != m and i.target.rpartition(".")[2].startswith("_") and not i.target.endswith("__main__")]
    assert not bad, "private names imported across modules:\n" + "\n".join(bad)


def test_imports_go_down_the_layers():
    rank = {name: k for k, (name, _) in enumerate(LAYERS)}
    bad = []
    for m in modules():
        for i in imports(m):
            mine = max(rank[layer_of(m)], rank[CLI_LAYER]) if i.in_cli else rank[layer_of(m)]
            if rank[layer_of(i.target)] > mine:
                bad.append(f"{m}:{i.line} ({LAYERS[mine][0]}) imports {i.target} ({layer_of(i.target)})")
    assert not bad, "imports that go up a layer:\n" + "\n".join(bad)
