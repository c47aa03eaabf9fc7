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


def free_udp_port() -> int:
    """A UDP port free at the time of asking, for a client that binds it itself (MAVSDK): have
    it bind before the bridge starts. Where we open the socket ourselves, `gcs.udpin_any_port`
    binds first and so cannot race."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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
