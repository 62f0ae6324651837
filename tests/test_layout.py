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
