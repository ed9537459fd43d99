"""Package boundaries (an AST check of every import): no module imports another package's private module or private
name — ``posealign_jax.<pkg>._x`` (or ``from posealign_jax.<pkg> import _x``) outside ``<pkg>`` — in src/, benchmarks/
or experiments/; the top level's private modules (``_types``, ``_io``) serve only the package itself; ``priors`` (the
weights and the world) never imports ``pipeline`` (the orchestrator)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SRC = ROOT / "src"
FOLDERS = ("src", "benchmarks", "experiments")


def _module_parts(path: Path) -> list[str] | None:
    """The dotted module name of a file under src/ as parts (a package's ``__init__`` is the package), else None."""
    try:
        rel = path.relative_to(SRC)
    except ValueError:
        return None
    parts = list(rel.with_suffix("").parts)
    return parts[:-1] if parts[-1] == "__init__" else parts


def imported_names(path: Path) -> list[tuple[int, list[str]]]:
    """(line, absolute dotted name as parts) of everything ``path`` imports; ``from M import n`` gives ``M.n``."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    here = _module_parts(path)
    package = None if here is None else (here if path.name == "__init__.py" else here[:-1])
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, alias.name.split(".")) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                assert package is not None, f"{path}:{node.lineno}: a relative import outside src/"
                base = package[: len(package) - node.level + 1] + (node.module.split(".") if node.module else [])
            else:
                base = node.module.split(".")
            out += [(node.lineno, base + [alias.name]) for alias in node.names if alias.name != "*"]
    return out


def private_violation(path: Path, parts: list[str]) -> str | None:
    """Why importing ``parts`` from ``path`` crosses a boundary, or None."""
    if parts[0] != "posealign_jax" or len(parts) < 2:
        return None
    here = _module_parts(path)
    for depth in range(1, len(parts)):
        if parts[depth].startswith("_") and not parts[depth].startswith("__"):
            owner = parts[:depth]  # the package whose private module or name this is
            if here is None or here[: len(owner)] != owner:
                return f"{'.'.join(parts)} is private to {'.'.join(owner)}"
            return None
    return None



def test_the_check_sees_every_form_of_a_private_import(tmp_path):
    bench = ROOT / "benchmarks" / "x.py"
    assert private_violation(bench, ["posealign_jax", "geometry", "_poisson", "HostCholesky"])
    assert private_violation(bench, ["posealign_jax", "pipeline", "_stage"])
    assert private_violation(bench, ["posealign_jax", "models", "_clip_helper"])
    assert private_violation(bench, ["posealign_jax", "_io", "write_json"])
    inside = SRC / "posealign_jax" / "priors" / "_bundle.py"
    assert private_violation(inside, ["posealign_jax", "priors", "_vocab", "PROMPT_SUFFIX"]) is None
    assert private_violation(inside, ["posealign_jax", "_io", "sha256"]) is None
    assert private_violation(inside, ["posealign_jax", "models", "_t5", "T5EncoderModule"])
    assert private_violation(bench, ["posealign_jax", "geometry", "HostCholesky"]) is None
    f = tmp_path / "m.py"
    f.write_text("import posealign_jax.models._conv as c\nfrom posealign_jax.pipeline import _stage\n")
    assert [p for _, p in imported_names(f)] == [["posealign_jax", "models", "_conv"], ["posealign_jax", "pipeline", "_stage"]]


@pytest.mark.parametrize("folder", FOLDERS)
def test_no_import_of_another_packages_private_module(folder):
    bad = []
    for path in sorted((ROOT / folder).rglob("*.py")):
        if any(part.startswith(("_work", ".")) for part in path.relative_to(ROOT).parts):
            continue  # experiments/_work: git-ignored scratch (old checkouts, run folders), not the project's code
        for line, parts in imported_names(path):
            why = private_violation(path, parts)
            if why:
                bad.append(f"{path.relative_to(ROOT)}:{line}: {why}")
    assert not bad, "\n".join(bad)


def test_priors_does_not_import_pipeline():
    bad = [f"{p.relative_to(ROOT)}:{line}" for p in sorted((SRC / "posealign_jax" / "priors").rglob("*.py"))
           for line, parts in imported_names(p) if parts[:2] == ["posealign_jax", "pipeline"]]
    assert not bad, bad


def test_every_package_init_has_a_docstring_listing_its_public_names():
    for init in sorted((SRC / "posealign_jax").rglob("__init__.py")):
        tree = ast.parse(init.read_text(encoding="utf-8"))
        doc = ast.get_docstring(tree)
        assert doc, f"{init}: no docstring"
        names = next((ast.literal_eval(n.value) for n in tree.body if isinstance(n, ast.Assign)
                      and any(getattr(t, "id", None) == "__all__" for t in n.targets)), [])
        missing = [n for n in names if f"``{n}``" not in doc]
        assert not missing, f"{init}: docstring does not list {missing}"
        assert not any(isinstance(n, ast.FunctionDef) and n.name == "__getattr__" for n in tree.body), f"{init}: lazy __getattr__"


def test_code_comments_and_the_readme_cite_results_not_sessions():
    """Measurements are cited by their RESULTS section, never by which session took them (issue 29)."""
    import re

    word = re.compile(r"\bsessions?\b", re.IGNORECASE)
    allowed = re.compile(r"test session", re.IGNORECASE)  # pytest's own term
    files = sorted((SRC / "posealign_jax").rglob("*.py")) + [ROOT / "README.md"]
    bad = [f"{p.relative_to(ROOT)}:{i}" for p in files for i, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1)
           if word.search(allowed.sub("", line))]
    assert not bad, "\n".join(bad)
    assert sum(1 for _ in (ROOT / "README.md").open(encoding="utf-8")) <= 250
