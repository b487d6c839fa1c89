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


@pytest.fixture
def viser_hosts(monkeypatch):
    """The host every ``viser.ViserServer`` is started with during the test."""
    import viser
    hosts = []
    real = viser.ViserServer

    class Recording(real):
        def __init__(self, host="0.0.0.0", *args, **kwargs):     # viser's own default: every interface
            hosts.append(host)
            super().__init__(host, *args, **kwargs)
    monkeypatch.setattr(viser, "ViserServer", Recording)
    monkeypatch.setattr(view.viser, "ViserServer", Recording)
    return hosts


def test_every_viser_server_listens_on_localhost_unless_told(viser_hosts, capsys):
    from workbench import demo
    demo.main(port=0, seconds=0.2)
    assert view.main(["--replay", str(EPISODE), "--seconds", "0.2", "--port", "0"]) == 0
    assert viser_hosts == ["127.0.0.1", "127.0.0.1"]
    assert view.main(["--replay", str(EPISODE), "--seconds", "0.2", "--port", "0", "--host", "0.0.0.0"]) == 0
    assert viser_hosts[-1] == "0.0.0.0"
    assert demo._parse_args(["--host", "0.0.0.0"]).host == "0.0.0.0" and demo._parse_args([]).host is None


def test_no_source_starts_viser_on_its_default_host():
    """viser.ViserServer() without host= listens on every interface: every call names one."""
    import re
    calls = []
    for folder in ("workbench", "hapticwam"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            for m in re.finditer(r"ViserServer\(([^)]*)\)", path.read_text()):
                calls.append((path.name, m.group(1)))
    assert calls, "no ViserServer call found"
    bare = [c for c in calls if "host" not in c[1]]
    assert bare == [], bare
