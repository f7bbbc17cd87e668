"""Packaging: one version source, every data file of assets/ in the wheel's package data, read
through assets.asset_path (the wheel itself is built and run by scripts/wheel_check.sh in CI)."""

import fnmatch
import tomllib

import app
from app.cli import main
from assets import asset_path
from tests.support.paths import REPO_ROOT


def _pyproject():
    return tomllib.loads((REPO_ROOT / "pyproject.toml").read_text(encoding="utf-8"))


def test_one_version_source(capsys):
    project = _pyproject()["project"]
    assert "version" not in project and "version" in project["dynamic"]
    assert _pyproject()["tool"]["setuptools"]["dynamic"]["version"] == {"attr": "app.__version__"}
    try:
        main(["--version"])
    except SystemExit as exc:
        assert exc.code == 0
    assert capsys.readouterr().out.strip() == f"kardan {app.__version__}"


def test_every_asset_is_package_data_and_found_through_asset_path():
    setuptools = _pyproject()["tool"]["setuptools"]
    globs = setuptools["package-data"]["assets"]
    left_out = setuptools["exclude-package-data"]["assets"]
    root = REPO_ROOT / "assets"
    data = [p for p in root.rglob("*") if p.is_file() and p.suffix not in (".py", ".pyc")]
    assert len(data) >= 4
    for path in data:
        rel = path.relative_to(root).as_posix()
        if rel in left_out or "__pycache__" in rel:
            continue
        assert any(fnmatch.fnmatch(rel, g) for g in globs), f"assets/{rel} would not be in the wheel"
        assert asset_path(*rel.split("/")) == path
    find = setuptools["packages"]["find"]["include"]
    assert {"app", "protocol", "plant", "assets"} <= set(find)
    assert (REPO_ROOT / "plant" / "__init__.py").is_file()
