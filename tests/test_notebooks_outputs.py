"""The committed notebooks carry their outputs, so a reader sees the figures on a code host without
running them.  Reads the notebooks' JSON only (no kernel); nbval (``.ci/test``) is what executes them.

Rules, per notebook in ``notebooks/``: every code cell was executed, in order, in one kernel
(execution counts 1, 2, 3, ...); at least one cell stored an output and at least one a PNG image;
no stored error; no Viser banner and no ``<iframe>`` (a code host strips it) in any output.
To refresh a notebook after changing it (from ``notebooks/``, on the ci profile):

    MUJOCO_GL=egl HAPTICWAM_PROFILE=ci OMP_NUM_THREADS=1 ../.venv/bin/jupyter nbconvert --to notebook \\
        --execute --inplace --ExecutePreprocessor.timeout=600 NN_name.ipynb
"""
import json
from pathlib import Path

import pytest

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))


def code_cells(path: Path) -> list[dict]:
    return [c for c in json.loads(path.read_text())["cells"] if c["cell_type"] == "code"]


def output_text(output: dict) -> str:
    """Everything textual an output stores (stream text, text/* and error fields), joined."""
    parts = [output.get("text", "")]
    for mime, value in output.get("data", {}).items():
        if mime.startswith("text/"):
            parts.append(value)
    parts += [output.get("ename", ""), output.get("evalue", "")]
    return "\n".join("".join(p) if isinstance(p, list) else str(p) for p in parts)


def test_there_are_notebooks():
    assert len(NOTEBOOKS) >= 10, NOTEBOOKS


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_a_committed_notebook_was_executed_top_to_bottom(path):
    cells = code_cells(path)
    counts = [c["execution_count"] for c in cells]
    unrun = [i for i, n in enumerate(counts) if n is None]
    assert not unrun, f"{path.name}: code cells {unrun} were not executed (execution_count null)"
    assert counts == list(range(1, len(cells) + 1)), f"{path.name}: not one top-to-bottom run: {counts}"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_a_committed_notebook_stores_outputs_and_a_figure(path):
    outputs = [o for c in code_cells(path) for o in c.get("outputs", [])]
    assert outputs, f"{path.name}: no stored output"
    assert any("image/png" in o.get("data", {}) for o in outputs), f"{path.name}: no stored PNG figure"
    errors = [o.get("ename") for o in outputs if o["output_type"] == "error"]
    assert not errors, f"{path.name}: stored errors {errors}"
    for o in outputs:
        text = output_text(o)
        assert "(viser)" not in text and "Websocket" not in text, f"{path.name}: Viser's banner in an output"
        assert "<iframe" not in text, f"{path.name}: an <iframe> output (stripped on a code host)"


def test_the_rules_catch_an_unexecuted_notebook(tmp_path):
    nb = {"cells": [{"cell_type": "code", "execution_count": None, "outputs": [], "source": ["1"]}]}
    path = tmp_path / "x.ipynb"
    path.write_text(json.dumps(nb))
    with pytest.raises(AssertionError, match="not executed"):
        test_a_committed_notebook_was_executed_top_to_bottom(path)
    with pytest.raises(AssertionError, match="no stored output"):
        test_a_committed_notebook_stores_outputs_and_a_figure(path)
