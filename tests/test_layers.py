"""The package's architecture is a checked contract: layers (import-linter, configured in
pyproject.toml) and no import circle between the package's parts."""

from __future__ import annotations

from pathlib import Path

import grimp
from importlinter.cli import lint_imports

ROOT = Path(__file__).resolve().parent.parent


def test_import_linter_contracts_are_kept(capsys):
    status = lint_imports(config_filename=str(ROOT / "pyproject.toml"), no_cache=True, no_logo=True)
    report = capsys.readouterr().out
    assert status == 0, report
    assert "2 kept, 0 broken" in report


def part(module: str) -> str:
    """``cqi.policy.export`` -> ``cqi.policy``."""
    return ".".join(module.split(".")[:2])


def test_no_import_circle_between_the_packages_parts():
    graph = grimp.build_graph("cqi", exclude_type_checking_imports=True)
    edges: dict[str, set[str]] = {}
    for module in graph.modules:
        for imported in graph.find_modules_directly_imported_by(module):
            if part(module) != part(imported):
                edges.setdefault(part(module), set()).add(part(imported))

    def reaches(a: str, b: str) -> bool:
        seen, stack = set(), [a]
        while stack:
            for c in edges.get(stack.pop(), ()):
                if c == b:
                    return True
                if c not in seen:
                    seen.add(c)
                    stack.append(c)
        return False

    circles = sorted({tuple(sorted((a, b))) for a in edges for b in edges[a] if reaches(b, a)})
    assert not circles
    assert {"cqi.core", "cqi.policy", "cqi.rules", "cqi.training", "cqi.learners", "cqi.tailor", "cqi.cli"} <= set(
        edges
    ) | {b for v in edges.values() for b in v}
