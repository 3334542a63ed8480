"""The house rules a newcomer relies on: the import direction of ARCHITECTURE.md, short functions in
the app, a README that is a map whose links resolve, test data inside the clone, and screenshots
of the model that ships."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("vitatouch", "storage", "finetune", "app", "benchmarks", "cli")
# Which packages each may import (docs/architecture.md: cli -> benchmarks -> app -> finetune ->
# (vitatouch, storage); vitatouch and storage never import each other, nothing imports cli).
ALLOWED = {
    "vitatouch": set(),
    "storage": set(),
    "finetune": {"vitatouch", "storage"},
    "app": {"vitatouch", "storage", "finetune"},
    "benchmarks": {"vitatouch", "storage", "finetune", "app"},
    "cli": {"vitatouch", "storage", "finetune", "app", "benchmarks"},
}


def _imports(path: Path) -> set[str]:
    """Top-level package names a module imports, at module level or inside functions."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


@pytest.mark.parametrize("package", PACKAGES)
def test_a_package_imports_only_those_below_it(package):
    wrong = {}
    for path in sorted((REPO / package).rglob("*.py")):
        reached = (_imports(path) & set(PACKAGES)) - ALLOWED[package] - {package}
        if reached:
            wrong[str(path.relative_to(REPO))] = sorted(reached)
    assert not wrong, f"{package} reaches up the import graph: {wrong}"


def test_no_function_in_the_app_is_longer_than_200_lines():
    long = []
    for path in sorted((REPO / "app").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                n = node.end_lineno - node.lineno + 1
                if n > 200:
                    long.append(f"{path.relative_to(REPO)}:{node.lineno} {node.name} ({n} lines)")
    assert not long, long


def test_the_readme_is_a_map_of_at_most_250_lines():
    assert len((REPO / "README.md").read_text(encoding="utf-8").splitlines()) <= 250


def test_the_readme_test_command_is_what_ci_runs():
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    ci = (REPO / ".ci" / "run").read_text(encoding="utf-8")
    command = next(line for line in ci.splitlines() if line.startswith("python3 -m venv"))
    assert command in readme


@pytest.mark.parametrize(
    "doc", [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))], ids=lambda p: p.name
)
def test_relative_links_in_the_docs_resolve(doc):
    text = doc.read_text(encoding="utf-8")
    broken = []
    for target in re.findall(r"\]\(([^)\s]+)\)", text):
        if re.match(r"[a-z]+:", target) or target.startswith("#"):
            continue
        if not (doc.parent / target.split("#")[0]).exists():
            broken.append(target)
    assert not broken, f"{doc.name} links to missing files: {broken}"


def test_no_absolute_path_of_a_machine_in_the_docs():
    for doc in [REPO / "README.md", *(REPO / "docs").glob("*.md")]:
        assert not re.search(r"(?<![\w.])/(work|root|home)/", doc.read_text(encoding="utf-8")), doc.name


def test_the_tests_real_captures_live_in_the_clone_with_their_licences():
    from tests.realdata import DIGIT_BACKGROUND, TAXIM

    assert TAXIM.is_relative_to(REPO) and (TAXIM / "labels.csv").is_file()
    assert len(list(TAXIM.glob("press_*.png"))) == 49
    assert DIGIT_BACKGROUND.is_file()
    for folder in (TAXIM, DIGIT_BACKGROUND.parent):
        assert "MIT License" in (folder / "LICENSE").read_text(encoding="utf-8")


def test_the_shipped_screenshots_show_the_shipped_model():
    from vitatouch.checkpoint import default_checkpoint, read_revision

    # The full revision: a refit of meta.json (fusion, calibration) under the same weights too.
    shown = (REPO / "docs" / "screens" / "model.txt").read_text(encoding="utf-8").strip()
    assert shown == read_revision(default_checkpoint()), (
        "docs/screens/ show another model than checkpoints/default: retake them with docs/screens/take.py"
    )


def test_a_test_that_reads_beside_the_clone_fails_here_as_it_would_on_a_fresh_clone(tmp_path):
    from tests.conftest import BESIDE

    with pytest.raises(PermissionError, match="outside the repository"):
        open(BESIDE / "data" / "real" / "README.md")
    (tmp_path / "ok.txt").write_text("inside the test's own folder")  # elsewhere is fine
    assert (tmp_path / "ok.txt").read_text()


def test_the_command_line_loads_no_model_code_until_a_command_runs():
    """``vitatouch --help`` (and a typo's error) answers at once: the command line imports what a
    command needs inside that command, never torch, the app or the store at its top."""
    import subprocess
    import sys

    code = "import sys, cli; cli.build_parser(); print(sorted(m for m in sys.modules if m.split('.')[0] in " \
        "('torch', 'app', 'storage', 'finetune', 'benchmarks', 'gradio', 'numpy')))"  # fmt: skip
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout
