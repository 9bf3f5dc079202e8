"""pyproject lists every package (it must: schemas/ is mapped in, so nothing is found)."""

from __future__ import annotations

from pathlib import Path

import pytest

tomllib = pytest.importorskip("tomllib")

REPO = Path(__file__).resolve().parents[1]


def test_every_package_in_the_tree_is_listed_and_nothing_else() -> None:
    config = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(config["packages"])
    found = {
        ".".join(p.parent.relative_to(REPO).parts)
        for p in (REPO / "cvtstream").rglob("__init__.py")
    }
    assert listed == found | {"cvtstream.schemas"}
    assert config["package-dir"] == {"cvtstream.schemas": "schemas"}
    assert (REPO / "schemas" / "__init__.py").exists()
