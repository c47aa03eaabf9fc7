"""Shared helpers for the real-client tests: the blimp binary, free ports, a running bridge."""

import os
import pathlib
import signal
import socket
import subprocess
import time

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]


def blimp_bin() -> pathlib.Path:
    """The binary under test: $BLIMP_BIN, else the release build (tests/run.sh builds it)."""
    path = pathlib.Path(os.environ.get("BLIMP_BIN", ROOT / "target" / "release" / "blimp"))
    if not path.exists():
        raise RuntimeError(f"blimp binary not found at {path}; run `cargo build --release` or set BLIMP_BIN")
    return path


def _ephemeral_low() -> int:
    try:
        return int(pathlib.Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768


_EPHEMERAL_LOW = _ephemeral_low()
_LOW = max(1024, _EPHEMERAL_LOW - 10_000)
_SPAN = _EPHEMERAL_LOW - _LOW
_next = os.getpid() % _SPAN


def _unclaimed_port(kind) -> int:
    """A port free when asked for, below the kernel's ephemeral range, where no socket bound to
    port 0 (the bridge's own, a client's, another test's) can be given it before its user binds
    it: a port asked of the kernel and released can be. Taken in turn, so never twice."""
    global _next
    for _ in range(_SPAN):
        port = _LOW + _next % _SPAN
        _next += 1
        with socket.socket(socket.AF_INET, kind) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    raise RuntimeError(f"no free port in {_LOW}..{_LOW + _SPAN}")


def free_udp_port() -> int:
    """A UDP port for one side (the bridge's `udpin`, or a client that binds it itself, as
    MAVSDK does) to bind some time later. Where we open the socket ourselves,
    `gcs.udpin_any_port` binds at once and so needs none."""
    return _unclaimed_port(socket.SOCK_DGRAM)


def free_tcp_port() -> int:
    """A TCP port for the bridge to listen on some time later (see `free_udp_port`)."""
    return _unclaimed_port(socket.SOCK_STREAM)


class Bridge:
    """A `blimp serve` (or `blimp sim`) process; stops it (SIGTERM, then SIGKILL) on exit."""

    def __init__(self, args, log_path):
        # The MAVLink service tests fly on the `truth` localization: they test the services,
        # not the CNN (tests/closed_loop.rs flies the CNN).
        if args and args[0] in ("sim", "serve") and "--localization" not in args:
            args = [args[0], "--localization", "truth", *args[1:]]
        self.log = open(log_path, "w")
        self.proc = subprocess.Popen([str(blimp_bin()), *args], stdout=self.log, stderr=subprocess.STDOUT)

    def stop(self, timeout=10.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.log.close()
        return self.proc.returncode


@pytest.fixture
def bridge_factory(tmp_path):
    started = []

    def start(*args):
        b = Bridge(list(args), tmp_path / f"bridge-{len(started)}.log")
        started.append(b)
        time.sleep(0.2)
        assert b.proc.poll() is None, (tmp_path / f"bridge-{len(started) - 1}.log").read_text()
        return b

    yield start
    for b in started:
        b.stop()


SPEED = "5"  # simulated seconds per wall second: keeps flights short


@pytest.fixture
def serve(bridge_factory, tmp_path):
    """Starts `blimp serve` sending to a fresh UDP port and returns a connected
    pymavlink ground station (gcs.Gcs). `state` is the --state-dir (default: a temp dir);
    extra arguments go to the bridge. The bridge is stopped at the end of the test."""
    from gcs import Gcs

    opened = []

    def start(*extra, state=None, speed=SPEED):
        g = Gcs()
        opened.append(g)
        state = state or (tmp_path / "state")
        bridge = bridge_factory("serve", "--speed", speed, "--mavlink", f"udpout:127.0.0.1:{g.port}",
                                "--state-dir", str(state), "-q", *extra)
        return bridge, g.connect()

    yield start
    for g in opened:
        g.close()
