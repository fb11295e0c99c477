"""The layering rule of docs/design.md, checked by reading every module's imports.

Algorithm modules (envs, OPI, classifiers, quotient MDP, options, DQN, pictures) know nothing
of Hydra, OmegaConf or MLflow, nor of the pipeline that composes them; ``reports`` reads the
MLflow store but does not reach into the pipeline. Function-level (lazy) imports count too.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[2] / "src" / "opi_runner"
CONFIG_AND_TRACKING = ("hydra", "omegaconf", "mlflow")
LAYERS = {
    "pipeline": (),
    "reports": ("hydra", "omegaconf", "opi_runner.pipeline"),
}
ALGORITHM_FORBIDDEN = (*CONFIG_AND_TRACKING, "opi_runner.pipeline", "opi_runner.reports")


def imported_modules(path: Path, root: Path = PACKAGE) -> set[str]:
    """Every module ``path`` (under the package dir ``root``) imports, at any depth of its code,
    relative imports resolved."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = ".".join(("opi_runner", *path.relative_to(root).parent.parts))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                names.add(".".join([*base, *([node.module] if node.module else [])]))
            elif node.module:
                names.add(node.module)
    return names


def violations(path: Path, root: Path = PACKAGE) -> list[str]:
    forbidden = LAYERS.get(path.relative_to(root).parts[0], ALGORITHM_FORBIDDEN)
    return sorted(
        name for name in imported_modules(path, root) if any(name == f or name.startswith(f + ".") for f in forbidden)
    )


MODULES = sorted(PACKAGE.rglob("*.py"))


@pytest.mark.parametrize("path", MODULES, ids=[str(p.relative_to(PACKAGE)) for p in MODULES])
def test_module_respects_its_layer(path: Path) -> None:
    assert violations(path) == [], f"{path.relative_to(PACKAGE)} imports {violations(path)}"


def test_the_check_sees_lazy_and_relative_imports(tmp_path: Path) -> None:
    """The inspection itself: an import inside a function and a relative import are found."""
    root = tmp_path / "opi_runner"
    (root / "envs").mkdir(parents=True)
    probe = root / "envs" / "probe.py"
    probe.write_text("def f():\n    import mlflow\n    from ..pipeline import schema\n")
    assert violations(probe, root) == ["mlflow", "opi_runner.pipeline"]
    (root / "pipeline").mkdir()
    (root / "pipeline" / "probe.py").write_text(probe.read_text())
    assert violations(root / "pipeline" / "probe.py", root) == []
    assert len(MODULES) > 40 and any(p.parts[-2] == "pipeline" for p in MODULES)
