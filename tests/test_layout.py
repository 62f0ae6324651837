"""The house's one-way data flow: the library never imports the download scripts."""
from __future__ import annotations

import ast
from pathlib import Path

LIB = Path(__file__).resolve().parents[1] / "geo6dpose"


def _imported_modules(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    return names


def test_library_does_not_import_data_scripts():
    offenders = {str(p.relative_to(LIB.parent)): sorted(m for m in _imported_modules(p) if m.split(".")[0] == "data_scripts")
                 for p in LIB.rglob("*.py")}
    assert {k: v for k, v in offenders.items() if v} == {}


def test_atomic_writes_get_the_permissions_of_a_plain_open(tmp_path):
    import os

    from geo6dpose.io import atomic_write, write_json

    write_json(tmp_path / "a.json", {"x": 1})
    with atomic_write(tmp_path / "b.txt") as f:
        f.write("b")
    (tmp_path / "c.txt").write_text("c")
    plain = (tmp_path / "c.txt").stat().st_mode & 0o777
    assert plain == 0o666 & ~_umask_now()
    for name in ("a.json", "b.txt"):
        assert (tmp_path / name).stat().st_mode & 0o777 == plain, name  # not mkstemp's 0600
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]


def _umask_now() -> int:
    import os

    m = os.umask(0)
    os.umask(m)
    return m


# ---- the house's layout: one direction, no circles, rooms of a readable size ------------------

#: The method (the paper's stages and what they stand on). Nothing here imports the layers above.
CORE = frozenset({"bop", "features", "inference", "onboarding", "camera", "config", "errors", "geometry", "io",
                  "mesh", "paths", "provenance", "render", "runtime", "viz"})
#: The layers built on the core: the own-object API, the dataset pipeline, data generators, the paper
#: grid, its reports and book tooling, diagnostics and the command line.
APPLICATION = frozenset({"api", "own_object", "pipeline", "demo", "datagen", "experiments", "report",
                         "diagnostics", "cli", "__main__"})
MAX_LINES = 600


def _module_name(path: Path) -> str:
    rel = path.relative_to(LIB.parent).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def _is_module(name: str) -> bool:
    p = LIB.parent.joinpath(*name.split("."))
    return p.with_suffix(".py").is_file() or (p / "__init__.py").is_file()


def import_graph() -> dict[str, set[str]]:
    """``{module: the geo6dpose modules it imports}``, function-local imports included (the package
    root's lazy ``Geo6DPose`` attribute excepted: importing a submodule runs ``geo6dpose/__init__``)."""
    graph = {}
    for path in sorted(LIB.rglob("*.py")):
        me = _module_name(path)
        deps = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:  # relative import
                    pkg = me.split(".") if path.name == "__init__.py" else me.split(".")[:-1]
                    base = ".".join(pkg[: len(pkg) - node.level + 1] + ([base] if base else []))
                names = [f"{base}.{a.name}" if _is_module(f"{base}.{a.name}") else base for a in node.names]
            else:
                continue
            deps |= {n for n in names if n.split(".")[0] == "geo6dpose" and n != "geo6dpose" and n != me}
        graph[me] = {d if _is_module(d) else d.rsplit(".", 1)[0] for d in deps}
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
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


def _room(module: str) -> str:
    return module.split(".")[1] if "." in module else "__init__"


def test_no_import_circles_even_through_function_local_imports():
    assert _cycles(import_graph()) == []


def test_the_cycle_finder_sees_a_circle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_the_core_never_imports_the_application_layers():
    rooms = {_room(m) for m in import_graph()} - {"__init__"}
    assert rooms <= CORE | APPLICATION, f"classify the new room(s) {sorted(rooms - CORE - APPLICATION)}"
    upward = {m: sorted(d for d in deps if _room(d) in APPLICATION)
              for m, deps in import_graph().items() if _room(m) in CORE}
    assert {m: d for m, d in upward.items() if d} == {}


def test_no_library_file_holds_two_rooms():
    long = {str(p.relative_to(LIB.parent)): n for p in LIB.rglob("*.py")
            if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert long == {}, f"files over {MAX_LINES} lines: split them"


def test_the_readme_layout_names_every_module():
    readme = (LIB.parent / "README.md").read_text()
    layout = readme[readme.index("## Layout"):]
    layout = layout[: layout.index("```", layout.index("```") + 3)]
    missing = sorted(str(p.relative_to(LIB)) for p in LIB.rglob("*.py")
                     if p.stem not in ("__init__", "__main__") and p.stem not in layout)
    rooms = sorted(p.name for p in LIB.iterdir() if (p / "__init__.py").is_file() and f"{p.name}/" not in layout)
    assert (missing, rooms) == ([], [])
