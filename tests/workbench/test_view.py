"""``hapticwam view`` (workbench.view.main): port fallback, printed URL, clean shutdown."""
import re
import socket
from pathlib import Path

import pytest

from workbench import view

ROOT = Path(__file__).resolve().parents[2]
EPISODE = ROOT / "data_samples/dataset/episodes/egg_nominal_01000.npz"


@pytest.fixture
def busy_port():
    """A localhost port held by a listening socket for the test."""
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.bind(("127.0.0.1", 0))
    s.listen(1)
    yield s.getsockname()[1]
    s.close()


def refuses(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as c:
        c.settimeout(1.0)
        return c.connect_ex(("127.0.0.1", port)) != 0


def test_live_view_falls_back_from_a_busy_port_and_stops(busy_port, capsys):
    assert not view.port_is_free(busy_port)
    assert view.main(["--port", str(busy_port), "--seconds", "1", "--policy", "expert", "--task", "carton"]) == 0
    out = capsys.readouterr().out
    m = re.search(r"open http://localhost:(\d+)", out)
    assert m, out
    port = int(m.group(1))
    assert port != busy_port and f"port {busy_port} is busy; using port {port}" in out
    assert "live carton seed 101 with scripted expert" in out
    assert out.rstrip().endswith("server stopped")
    assert refuses(port), "the viewer's port still accepts connections after main returned"


def test_replay_view_runs_and_stops(capsys):
    assert view.main(["--replay", str(EPISODE), "--seconds", "0.5", "--port", "0"]) == 0
    out = capsys.readouterr().out
    port = int(re.search(r"open http://localhost:(\d+)", out).group(1))
    assert "replaying" in out and "egg" in out and refuses(port)
    assert view.main(["--replay", str(EPISODE.with_name("missing.npz"))]) == 2


def test_default_policy_says_which(tmp_path):
    policy, label = view.default_policy(None, checkpoints=tmp_path)
    assert policy == "expert" and "scripted expert" in label and "no shipped student" in label
    (tmp_path / "student").mkdir()
    (tmp_path / "student" / "config.json").write_text("{}")          # a broken checkpoint
    policy, label = view.default_policy(None, checkpoints=tmp_path)
    assert policy == "expert" and "did not load" in label
    assert view.default_policy("expert") == ("expert", "scripted expert")


def test_stop_server_is_idempotent():
    server = view.start_server(port=0)
    port = server.get_port()
    view.stop_server(server)
    view.stop_server(server)          # what the atexit hook does after a clean exit
    assert refuses(port)
