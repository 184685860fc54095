"""The packages' layers (docs/architecture.md, "The layers"): each imports only those below
it, read from every module's import statements (function-level ones included)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ABOVE = {
    "common": {"sim", "cts", "services", "evaluation"},
    "sim": {"cts", "services", "evaluation"},
    "cts": {"services", "evaluation"},
}
COMMANDS = {"sim/demo.py": {"cts"}}  # reads a run file: cts.config


def imported_packages(path: Path) -> set[str]:
    """The top-level packages a module imports, anywhere in it."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module.split(".")[0])
    return out


@pytest.mark.parametrize("package", sorted(ABOVE))
def test_a_package_imports_nothing_above_it(package: str) -> None:
    wrong = {}
    for path in sorted((ROOT / package).rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        bad = (imported_packages(path) & ABOVE[package]) - COMMANDS.get(rel, set())
        if bad:
            wrong[rel] = sorted(bad)
    assert wrong == {}


SHELL = ("deploy/**/*.sh", "deploy/**/*.sbatch", "scripts/*", ".ci/run", "*.md", "docs/*.md")


def test_every_module_a_script_or_the_docs_name_exists() -> None:
    """``python -m X`` and ``from X import a, b`` in the shell scripts, the batch scripts
    and the docs name modules and names of the project that exist (a moved module leaves no
    command behind)."""
    import importlib
    import importlib.util
    import re

    project = (*ABOVE, "services", "evaluation")
    missing, seen = {}, 0
    for pattern in SHELL:
        for path in sorted(p for p in ROOT.glob(pattern) if p.is_file()):
            text, where = path.read_text(), path.relative_to(ROOT).as_posix()
            for module in re.findall(r"\s-m\s+([A-Za-z_][\w.]*)", text):
                if module.split(".")[0] in project:
                    seen += 1
                    if importlib.util.find_spec(module) is None:
                        missing.setdefault(where, []).append(module)
            for module, names in re.findall(r"^\s*from ([\w.]+) import ([\w, ]+)$", text, re.M):
                if module.split(".")[0] in project:
                    seen += 1
                    got = importlib.import_module(module)
                    lost = [n for n in names.replace(" ", "").split(",") if not hasattr(got, n)]
                    if lost:
                        missing.setdefault(where, []).append(f"{module}: {lost}")
    assert missing == {}
    assert seen > 20  # the scripts and the docs do name modules


def test_the_check_sees_an_import_inside_a_function(tmp_path: Path) -> None:
    module = tmp_path / "m.py"
    module.write_text("def f():\n    from cts.config import RunConfig\n    import sim.env\n")
    assert imported_packages(module) == {"cts", "sim"}
