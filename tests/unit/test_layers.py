"""The package's layers and its freedom from import circles, as pyproject.toml declares them.

import-linter reads the real import graph (type-only imports included): the contracts must
hold, and a contract that the graph breaks must be reported broken, so the check can fail.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from importlinter import configuration
from importlinter.application.use_cases import lint_imports

ROOT = Path(__file__).resolve().parents[2]
configuration.configure()          # what the lint-imports command sets up before it lints


def test_the_declared_layers_and_acyclic_siblings_hold() -> None:
    assert lint_imports(config_filename=str(ROOT / "pyproject.toml"), cache_dir=None,
                        no_logo=True)


def test_a_layer_order_the_code_breaks_is_reported(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    """The engine above the commands is false of this code (commands import the engine)."""
    config = tmp_path / "reversed.toml"
    config.write_text('[tool.importlinter]\nroot_package = "cohaptic"\n\n'
                      '[[tool.importlinter.contracts]]\nname = "reversed"\ntype = "layers"\n'
                      'layers = ["cohaptic.engine", "cohaptic.commands"]\n')
    assert not lint_imports(config_filename=str(config), cache_dir=None, no_logo=True)
    assert "reversed BROKEN" in capsys.readouterr().out
