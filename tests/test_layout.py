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
