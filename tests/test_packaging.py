"""pyproject.toml keeps every dependency to its tested major; .ci/setup asks for torch's CPU build."""
import re
import tomllib
from importlib.metadata import version
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[1]
PROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
REQUIREMENTS = [Requirement(r) for r in PROJECT["dependencies"] + PROJECT["optional-dependencies"]["dev"]]


@pytest.mark.parametrize("req", REQUIREMENTS, ids=[r.name for r in REQUIREMENTS])
def test_every_dependency_is_bounded_to_the_installed_major(req):
    uppers = [s for s in req.specifier if s.operator == "<"]
    assert len(uppers) == 1, f"{req}: needs one '<' bound (the next major)"
    installed = Version(version(req.name).split("+")[0])
    assert req.specifier.contains(installed, prereleases=True), f"{req} excludes the installed {installed}"
    upper = Version(uppers[0].version)
    nxt = Version(f"{installed.major + 1}") if installed.major > 0 else Version("1")
    assert upper == nxt, f"{req}: upper bound {upper}, expected the next major {nxt} of the tested {installed}"


def test_setup_asks_for_the_cpu_build_of_torch():
    setup = (ROOT / ".ci" / "setup").read_text()
    assert re.search(r'TORCH="torch==\$\{HAPTICWAM_TORCH_VERSION:-[\d.]+\}\+cpu"', setup)
    assert "https://download.pytorch.org/whl/cpu" in setup and "--extra-index-url" in setup
    assert setup.index('pip install -q "$TORCH"') < setup.index('pip install -q -e ".[dev]"')   # torch first
    assert version("torch").endswith("+cpu")
