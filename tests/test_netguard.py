"""The suite's network guard (tests/netguard/sitecustomize.py, installed by tests/conftest.py): a default
test that connects beyond this machine fails, in this process and in its Python subprocesses, even when
the code under test swallows the error; a test marked `network` runs without the guard."""

import errno
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest

pytest_plugins = ["pytester"]
TESTS = Path(__file__).parent
OUTSIDE = ("192.0.2.1", 9)  # TEST-NET-1 (RFC 5737): never routed


@pytest.fixture
def expect_blocked(request):
    """Lets this test reach out on purpose: the attempts it made are read, then forgotten."""
    record = Path(os.environ["ROBOT_DIFT_TEST_NETGUARD"])
    start = record.stat().st_size
    seen: list[str] = []
    yield seen
    with open(record) as f:
        f.seek(start)
        seen.extend(f.read().split()[1::2])
    request.node._netguard_start = record.stat().st_size


@pytest.mark.parametrize(
    "address, local",
    [
        (("127.0.0.1", 80), True),
        (("::1", 80, 0, 0), True),
        (("localhost", 80), True),
        (("0.0.0.0", 80), True),
        ("/tmp/some.sock", True),
        (("10.0.0.1", 80), False),
        (("192.0.2.1", 9), False),
        (("pypi.org", 443), False),
        (("2001:db8::1", 443, 0, 0), False),
    ],
)
def test_what_counts_as_this_machine(address, local):
    from conftest import netguard

    assert netguard.is_local(address) is local


def test_a_connect_outside_fails_and_is_recorded(expect_blocked):
    with pytest.raises(OSError) as err:
        socket.create_connection(OUTSIDE, timeout=5)
    assert err.value.errno == errno.ENETUNREACH and "network blocked (192.0.2.1:9)" in str(err.value)
    assert expect_blocked == []  # read at teardown
    # the loopback stays open
    with socket.create_server(("127.0.0.1", 0)) as server:
        socket.create_connection(server.getsockname(), timeout=5).close()


def test_a_python_subprocess_is_guarded_too(expect_blocked):
    code = "import socket; socket.create_connection(('192.0.2.1', 9), timeout=5)"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1 and "network blocked (192.0.2.1:9)" in proc.stderr, proc.stderr[-2000:]


def test_a_swallowed_connect_still_fails_the_test(pytester, monkeypatch):
    # the inner session installs its own copy of the guard: put this session's back afterwards
    for name in ("connect", "connect_ex"):
        monkeypatch.setattr(socket.socket, name, getattr(socket.socket, name))
    for key in ("ROBOT_DIFT_CACHE", "_ROBOT_DIFT_TEST_CACHE_OWNER", "ROBOT_DIFT_TEST_NETGUARD", "PYTHONPATH"):
        monkeypatch.setenv(key, os.environ.get(key, ""))
    shutil.copytree(TESTS / "netguard", pytester.path / "netguard")
    pytester.makeconftest((TESTS / "conftest.py").read_text())
    pytester.makeini("[pytest]\nmarkers =\n    network: reaches the network\n    heavy: out of --fast\n")
    pytester.makepyfile(
        test_inner=f"""
        import socket
        import pytest

        def test_swallows():
            try:
                socket.create_connection({OUTSIDE!r}, timeout=1)
            except OSError:
                pass  # a client that retries or falls back quietly

        def test_stays_home():
            with socket.create_server(("127.0.0.1", 0)) as server:
                socket.create_connection(server.getsockname(), timeout=5).close()

        @pytest.mark.network
        def test_marked_network():
            sock = socket.socket()
            sock.setblocking(False)
            try:
                sock.connect({OUTSIDE!r})  # the real stack answers (in progress / unreachable)
            except OSError as err:
                assert "network blocked" not in str(err)
            finally:
                sock.close()
        """
    )
    result = pytester.runpytest("-p", "no:cacheprovider", "-p", "no:xdist")
    result.assert_outcomes(passed=3, errors=1)
    result.stdout.fnmatch_lines(["*test_swallows reached the network (192.0.2.1:9)*"])
