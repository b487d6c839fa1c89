"""The import-linter contracts of pyproject.toml hold: no import runs back up the layers (DESIGN, Layout)."""
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CONFIG = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]
LINT = "from importlinter.cli import lint_imports_command; lint_imports_command()"


def _lint(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", LINT, "--no-cache", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=300)


def test_contracts_name_the_layers():
    contracts = {c["id"]: c for c in CONFIG["contracts"]}
    assert CONFIG["root_packages"] == ["hapticwam", "workbench"] and CONFIG["include_external_packages"]
    layers = contracts["layers"]
    assert layers["type"] == "layers" and layers["containers"] == ["hapticwam"] and layers["exhaustive"]
    assert layers["layers"] == ["cli", "quickstart | bench", "eval", "train | policy", "models | sim", "data", "cliargs",
                                "configs | checkpoint", "fileio | errors"]
    assert contracts["sim-models"]["modules"] == ["hapticwam.sim", "hapticwam.models"]
    assert contracts["no-ui"]["source_modules"] == ["hapticwam"]
    assert set(contracts["no-ui"]["forbidden_modules"]) == {"workbench", "ipywidgets", "viser"}


def test_import_contracts_are_kept():
    r = _lint()
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"{len(CONFIG['contracts'])} kept, 0 broken" in r.stdout, r.stdout


def test_an_upward_import_breaks_a_contract(tmp_path):
    """The checker sees real arrows: models import data, so "data above models" must break."""
    cfg = tmp_path / "importlinter.toml"
    cfg.write_text('[tool.importlinter]\nroot_packages = ["hapticwam"]\n\n[[tool.importlinter.contracts]]\n'
                   'name = "upside down"\ntype = "layers"\nlayers = ["hapticwam.data", "hapticwam.models"]\n')
    r = _lint("--config", str(cfg))
    assert r.returncode == 1, r.stdout + r.stderr
    assert "hapticwam.models is not allowed to import hapticwam.data" in r.stdout, r.stdout
