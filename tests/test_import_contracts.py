"""The import contracts of pyproject.toml (``lint-imports``): kept by the code as it is, and
broken, with a message naming the import, as soon as a lower layer imports a higher one."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LINT = Path(sys.executable).with_name("lint-imports")

pytestmark = pytest.mark.skipif(not LINT.exists(), reason=f"{LINT} not installed")


def _lint(tree: Path) -> subprocess.CompletedProcess:
    env = {"PATH": "/usr/bin:/bin", "PYTHONPATH": f"{tree}:{tree / 'plugins'}"}
    return subprocess.run(
        [str(LINT), str(tree / "pyproject.toml"), "--no-cache"],
        cwd=tree, env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    """A copy of the packages and the contracts, to change without touching the checkout."""
    dst = tmp_path_factory.mktemp("tree")
    ignore = shutil.ignore_patterns("__pycache__", "*.egg-info")
    shutil.copytree(ROOT / "topocli", dst / "topocli", ignore=ignore)
    shutil.copytree(ROOT / "plugins", dst / "plugins", ignore=ignore)
    shutil.copy(ROOT / "pyproject.toml", dst / "pyproject.toml")
    return dst


def test_the_code_keeps_every_contract(tree):
    r = _lint(tree)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "Contracts: 6 kept, 0 broken." in r.stdout


def test_no_contract_lists_exceptions():
    """Every contract holds without ``ignored_imports``: no known upward import is tolerated."""
    import tomllib

    doc = tomllib.loads((ROOT / "pyproject.toml").read_text())
    contracts = doc["tool"]["importlinter"]["contracts"]
    assert len(contracts) == 6
    assert [c["name"] for c in contracts if c.get("ignored_imports")] == []


def _lint_with(tree: Path, added: dict[str, str]) -> subprocess.CompletedProcess:
    """``lint-imports`` with a line appended to some files of the tree (put back after)."""
    texts = {path: (tree / path).read_text() for path in added}
    try:
        for path, line in added.items():
            (tree / path).write_text(texts[path] + f"\n{line}  # noqa: E402\n")
        return _lint(tree)
    finally:
        for path, text in texts.items():
            (tree / path).write_text(text)


def test_an_upward_import_breaks_the_layers_contract(tree):
    r = _lint_with(
        tree,
        {
            "topocli/graph/model.py": "from topocli.eval import metrics",
            "plugins/topocli_sad/__init__.py": "import topocli_hog",
            "topocli/methods/layers/netvlad.py": "from topocli.methods import retrieval",
        },
    )
    assert r.returncode == 1
    # the plugins' contract breaks too: through graph.model they now reach topocli.eval
    assert "Contracts: 2 kept, 4 broken." in r.stdout
    assert "topocli.methods.layers is not allowed to import topocli.methods.retrieval:" in r.stdout
    assert "- topocli.methods.layers.netvlad -> topocli.methods.retrieval" in r.stdout
    assert "topocli.graph is not allowed to import topocli.eval:" in r.stdout
    assert "- topocli.graph.model -> topocli.eval.metrics" in r.stdout
    assert "topocli_sad is not allowed to import topocli_hog:" in r.stdout


def test_a_plugin_reaching_for_the_factory_breaks_the_plugins_contract(tree):
    added = {"plugins/topocli_sad/localizer.py": "from topocli.backends import create_backend"}
    r = _lint_with(tree, added)
    assert r.returncode == 1
    assert "Contracts: 5 kept, 1 broken." in r.stdout
    assert "topocli_sad is not allowed to import topocli.backends:" in r.stdout
    assert "topocli_sad.localizer -> topocli.backends (l." in r.stdout


def _private_imports(root: Path) -> list[str]:
    """``from topocli.X import _name`` (or a plugin's) in another module than the one that
    defines it: a private name used across modules is an interface nobody declared."""
    import ast

    found = []
    for path in sorted([*(root / "topocli").rglob("*.py"), *(root / "plugins").rglob("*.py")]):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                top = node.module.split(".")[0]
                if top == "topocli" or top.startswith("topocli_"):
                    for alias in node.names:
                        if alias.name.startswith("_") and not alias.name.startswith("__"):
                            found.append(f"{path.relative_to(root)}: {node.module}.{alias.name}")
    return found


def test_no_module_imports_another_modules_private_names(tmp_path):
    assert _private_imports(ROOT) == []
    bad = tmp_path / "topocli" / "x.py"
    bad.parent.mkdir()
    bad.write_text("from topocli.methods.layers.graph import _hidden, visible\n")
    (tmp_path / "plugins").mkdir()
    assert _private_imports(tmp_path) == ["topocli/x.py: topocli.methods.layers.graph._hidden"]
