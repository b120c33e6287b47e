# SPDX-License-Identifier: Apache-2.0
"""Structure of the kse package, read from its source with ast: no import cycle (top-level and
function-level imports alike), no function over 80 lines, and `import kse` without torch."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

PKG = Path(__file__).resolve().parents[2] / "python" / "kse"
MAX_FUNCTION_LINES = 80


def _modules() -> dict[str, tuple[Path, bool]]:
    """Dotted name -> (file, is_package) for every .py and .pyi (the _core stub) of kse."""
    mods: dict[str, tuple[Path, bool]] = {}
    for p in sorted([*PKG.rglob("*.py"), *PKG.rglob("*.pyi")]):
        parts = list(p.relative_to(PKG.parent).with_suffix("").parts)
        is_pkg = parts[-1] == "__init__"
        if is_pkg:
            parts = parts[:-1]
        mods[".".join(parts)] = (p, is_pkg)
    return mods


def _import_graph() -> dict[str, set[str]]:
    """Module -> kse modules it imports anywhere in its body (the static graph)."""
    mods = _modules()

    def resolve(name: str) -> str | None:
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = {m: set() for m in mods}
    for m, (path, is_pkg) in mods.items():
        pkg = m if is_pkg else m.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    head = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
                    base = ".".join([*head, *([node.module] if node.module else [])])
                # `from a import b`: the submodule a.b when there is one, else a itself
                targets = [
                    f"{base}.{a.name}" if f"{base}.{a.name}" in mods else base for a in node.names
                ]
            for t in targets:
                r = resolve(t)
                if r is not None and r != m:
                    graph[m].add(r)
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one node (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    x = stack.pop()
                    on_stack.discard(x)
                    comp.append(x)
                    if x == v:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return out


def test_cycle_finder_finds_a_known_cycle() -> None:
    g = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": set()}
    assert _cycles(g) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_import_graph_sees_function_level_imports() -> None:
    g = _import_graph()
    assert "kse.net.predictor" in g["kse"]  # the lazy kse.load_model, imported inside __getattr__
    assert (
        "kse.net.checkpoint" in g["kse.net.train"]
        and "kse.net.checkpoint" in g["kse.net.predictor"]
    )


def test_no_import_cycle() -> None:
    assert _cycles(_import_graph()) == []


def test_no_function_over_80_lines() -> None:
    long = []
    for p in sorted(PKG.rglob("*.py")):
        for node in ast.walk(ast.parse(p.read_text(), str(p))):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                first = min([node.lineno, *(d.lineno for d in node.decorator_list)])
                assert node.end_lineno is not None
                n = node.end_lineno - first + 1
                if n > MAX_FUNCTION_LINES:
                    long.append(f"{p.relative_to(PKG.parent)}:{node.lineno} {node.name} ({n})")
    assert long == []


def test_import_kse_does_not_import_torch_but_load_model_does() -> None:
    code = (
        "import sys, kse\n"
        "print('torch' in sys.modules)\n"
        "f = kse.load_model\n"
        "import kse.net.predictor\n"
        "print('torch' in sys.modules, f is kse.net.predictor.load_model)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "True", "True"]


# The layers of docs/design.md ("Layers"), lowest first. A module may import its own package and any
# lower layer; never a higher one, nor a sibling package of its own layer.
LAYERS: list[set[str]] = [
    {"kse._core", "kse._moved", "kse.gmm", "kse.dkpm", "kse.semantics"},
    {"kse.io"},
    {"kse.eval"},
    {"kse.track", "kse.net", "kse.sim", "kse.frontend"},
    {"kse.app"},
    {"kse.experiment"},
    {"kse.cli"},
    {"kse.__main__"},
]


def _unit(module: str) -> str | None:
    """The layer unit of a module: its package under kse, or the core module itself; None for the
    package's root (``kse/__init__.py``, a facade over the core and kse.track.filters)."""
    if module == "kse":
        return None
    parts = module.split(".")
    return ".".join(parts[:2])


def _rank(unit: str) -> int:
    for i, layer in enumerate(LAYERS):
        if unit in layer:
            return i
    raise AssertionError(f"{unit} is in no layer of LAYERS (docs/design.md)")


def _attribute_uses_of_kse(path: Path) -> set[str]:
    """``kse.<name>`` attribute reads in a module that does ``import kse``: the facade's names
    resolve to the module that defines them (kse.GsfFilter -> kse.track.filters)."""
    import kse

    tree = ast.parse(path.read_text(), str(path))
    if not any(
        isinstance(n, ast.Import) and any(a.name == "kse" for a in n.names) for n in ast.walk(tree)
    ):
        return set()
    out: set[str] = set()
    for n in ast.walk(tree):
        if isinstance(n, ast.Attribute) and isinstance(n.value, ast.Name) and n.value.id == "kse":
            obj = getattr(kse, n.attr, None)
            mod = getattr(obj, "__module__", None) or getattr(obj, "__name__", None)
            if isinstance(mod, str) and mod.startswith("kse."):
                out.add(mod)
    return out


def _type_only_imports(path: Path) -> set[str]:
    """kse modules imported only under ``if TYPE_CHECKING:`` (annotations; nothing runs)."""
    out: set[str] = set()
    for n in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(n, ast.If) and isinstance(n.test, ast.Name) and n.test.id == "TYPE_CHECKING":
            for s in ast.walk(n):
                if isinstance(s, ast.ImportFrom) and s.module:
                    out.add(s.module)
    return out


def _layer_violations(
    graph: dict[str, set[str]], uses: dict[str, set[str]] | None = None
) -> list[str]:
    """``a -> b`` for every import (or ``kse.<name>`` use) of a higher layer or of a sibling
    package of the same layer; the core modules (layer 0) may use each other."""
    bad = []
    for m, deps in sorted(graph.items()):
        um = _unit(m)
        if um is None:
            continue
        for d in sorted(deps | (uses or {}).get(m, set())):
            ud = _unit(d)
            if ud is None or ud == um or (_rank(ud) == 0 and _rank(um) == 0):
                continue
            if _rank(ud) >= _rank(um):
                bad.append(f"{m} -> {d}")
    return bad


def test_every_module_is_in_a_layer() -> None:
    for m in _modules():
        u = _unit(m)
        if u is not None:
            _rank(u)


def test_layer_checker_flags_upward_and_sibling_imports() -> None:
    g = {
        "kse.io.x": {"kse.net.y", "kse.gmm"},  # up to layer 3: bad; down to the core: fine
        "kse.net.y": {"kse.track.z", "kse.eval.w", "kse.net.v"},  # a sibling: bad
        "kse.gmm": {"kse._core"},
        "kse": {"kse.cli.q"},  # the facade is exempt
    }
    assert _layer_violations(g) == ["kse.io.x -> kse.net.y", "kse.net.y -> kse.track.z"]
    assert _layer_violations({"kse.frontend.a": set()}, {"kse.frontend.a": {"kse.app.b"}}) == [
        "kse.frontend.a -> kse.app.b"
    ]


def test_no_module_imports_a_higher_layer() -> None:
    mods = _modules()
    graph = {
        m: {d for d in deps if d not in _type_only_imports(mods[m][0])}
        for m, deps in _import_graph().items()
    }
    uses = {m: _attribute_uses_of_kse(path) for m, (path, _) in mods.items()}
    assert _layer_violations(graph, uses) == []


def test_old_module_paths_import_the_new_module_with_a_warning() -> None:
    """The 0.2 paths of kse/_moved.py give the very module at its new home (so isinstance and
    monkeypatch agree), with a DeprecationWarning naming it; each new home exists."""
    code = (
        "import importlib, json, warnings\n"
        "import kse._moved as mv\n"
        "out = {}\n"
        "for old, new in sorted(mv.MOVED.items()):\n"
        "    with warnings.catch_warnings(record=True) as w:\n"
        "        warnings.simplefilter('always')\n"
        "        m = importlib.import_module(old)\n"
        "    out[old] = [m is importlib.import_module(new), m.__name__,\n"
        "                [str(x.message) for x in w if x.category is DeprecationWarning]]\n"
        "from kse.commands.track import add_error_args\n"
        "import kse.cli.track\n"
        "out['attr'] = add_error_args is kse.cli.track.add_error_args\n"
        "print(json.dumps(out))\n"
    )
    import json

    out = json.loads(
        subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
        .stdout.strip()
        .splitlines()[-1]
    )
    from kse._moved import MOVED

    assert out.pop("attr") is True
    assert set(out) == set(MOVED)
    for old, (same, name, warned) in out.items():
        assert same and name == MOVED[old], old
        assert warned == [f"{old} moved to {MOVED[old]} in kse 0.3; the old path goes in 0.4"]


def _private_imports(sources: dict[str, str]) -> list[str]:
    """``module: from other import _name`` for every import of an underscore name of another kse
    module (kse._core, the compiled core, and dunder names aside): what modules share is public
    API in its home (issue 25)."""
    out = []
    for mod, text in sources.items():
        for node in ast.walk(ast.parse(text)):
            if not (isinstance(node, ast.ImportFrom) and node.module and not node.level):
                continue
            if not node.module.startswith("kse") or node.module == mod:
                continue
            for a in node.names:
                private = a.name.startswith("_") and not a.name.startswith("__")
                if private and a.name != "_core":
                    out.append(f"{mod}: from {node.module} import {a.name}")
    return out


def test_private_import_finder_flags_another_modules_underscore_name() -> None:
    src = {
        "kse.a": "from kse.b import _x, y\nfrom kse import _core\nfrom kse.a import _self",
        "kse.c": "from kse.b import __version__\nimport kse.b\nfrom numpy import _private",
    }
    assert _private_imports(src) == ["kse.a: from kse.b import _x"]


def test_no_module_imports_another_modules_private_name() -> None:
    sources = {m: p.read_text() for m, (p, _) in _modules().items() if p.suffix == ".py"}
    assert _private_imports(sources) == []
