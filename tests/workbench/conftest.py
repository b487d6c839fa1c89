import pytest
import viser


@pytest.fixture
def server():
    """A Viser server on a free localhost port, stopped after the test."""
    s = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield s
    s.stop()
