"""The test suite's network guard: a connect to anything but this machine fails, and is recorded.

tests/conftest.py installs it in the pytest process and puts this folder on PYTHONPATH, so every Python
subprocess a test starts (a `robot-dift` command, pip, a simulator worker) imports it at start-up as
`sitecustomize`. A blocked connect raises OSError(ENETUNREACH), as an offline machine would, and
appends `pid host:port` to the file named by ROBOT_DIFT_TEST_NETGUARD; conftest fails the test that
reached out even when the code under test swallowed the error. Tests marked `network` run without it.
Covered: TCP/UDP `connect` (so HTTP, websockets, pip); not covered: bare UDP `sendto`, non-Python
programs.
"""

from __future__ import annotations

import _socket
import errno
import ipaddress
import os
import socket

ENV = "ROBOT_DIFT_TEST_NETGUARD"
_LOCAL_NAMES = {"localhost", "localhost.localdomain", "ip6-localhost", ""}
state = {"record": None, "allowed": False}


def is_local(address) -> bool:
    """Whether a connect address stays on this machine (loopback, unspecified, or its own name)."""
    if not isinstance(address, tuple) or not address:  # AF_UNIX paths and the like
        return True
    host = address[0]
    if isinstance(host, bytes):
        host = host.decode(errors="replace")
    host = str(host).split("%", 1)[0].strip("[]")
    if host.lower() in _LOCAL_NAMES or host.lower().endswith(".localhost") or host == socket.gethostname():
        return True
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        return False  # any other name: resolving it already needs the network
    return ip.is_loopback or ip.is_unspecified


def _check(sock, address) -> None:
    if state["allowed"] or sock.family not in (socket.AF_INET, socket.AF_INET6) or is_local(address):
        return
    where = f"{address[0]}:{address[1]}" if len(address) > 1 else str(address[0])
    if state["record"]:
        with open(state["record"], "a") as f:
            f.write(f"{os.getpid()} {where}\n")
    raise OSError(
        errno.ENETUNREACH,
        f"robot-dift tests: network blocked ({where}); a test that needs it is marked @pytest.mark.network",
    )


def _connect(self, address):
    _check(self, address)
    return _socket.socket.connect(self, address)  # the C method: never another guard


def _connect_ex(self, address):
    _check(self, address)
    return _socket.socket.connect_ex(self, address)


def install(record: str | None) -> None:
    state["record"] = record
    socket.socket.connect = _connect
    socket.socket.connect_ex = _connect_ex


if os.environ.get(ENV):
    install(os.environ[ENV])
