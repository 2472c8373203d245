"""Starts a real `unidwm serve` (the binary cargo built: $UNIDWM_BIN, else target/debug or
target/release) on free loopback ports, and makes a `unidwm sim` sequence."""

import json
import os
import socket
import subprocess
import time
from pathlib import Path

import httpx
import pytest

from unidwm_client import Client

REPO = Path(__file__).resolve().parents[3]


def binary() -> str:
    if os.environ.get("UNIDWM_BIN"):
        return os.environ["UNIDWM_BIN"]
    for profile in ("debug", "release"):
        p = REPO / "target" / profile / "unidwm"
        if p.exists():
            return str(p)
    pytest.exit("no unidwm binary: run `cargo build` or set UNIDWM_BIN", returncode=2)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """`unidwm serve` on the given loopback addresses (free ports by default)."""

    def __init__(self, *args: str, addr: str = "127.0.0.1:0", grpc_addr: str = "127.0.0.1:0"):
        self.proc = subprocess.Popen(
            [binary(), "serve", "--addr", addr, "--grpc-addr", grpc_addr, *args],
            stdout=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True,
            env={**os.environ, "RUST_LOG": "warn"},
        )
        line = json.loads(self.proc.stdout.readline())
        assert line["event"] == "listening", line
        self.http = f"http://{line['http']}"
        self.grpc = line["grpc"]
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            try:
                if httpx.get(self.http + "/health/ready").status_code == 200:
                    return
            except httpx.TransportError:
                pass
            time.sleep(0.05)
        self.stop()
        raise RuntimeError("the server was not ready within 120 s")

    def kill(self):
        """SIGKILL, as a crash or an evicted pod: nothing is drained or saved."""
        self.proc.kill()
        self.proc.wait(30)

    def stop(self):
        self.proc.terminate()
        try:
            self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.proc.kill()


@pytest.fixture(scope="session")
def server():
    s = Server("--session-ttl-s", "120")
    yield s
    s.stop()


@pytest.fixture(scope="session")
def sequence(tmp_path_factory):
    """A 4-frame left turn of the synthetic world: `frames` (paths) and `meta` (sequence.json)."""
    out = tmp_path_factory.mktemp("seq")
    subprocess.run([binary(), "sim", "--seed", "1000001", "--command", "left", "--out", str(out)],
                   check=True, stdout=subprocess.DEVNULL)
    meta = json.loads((out / "sequence.json").read_text())
    return {"dir": out, "frames": [out / f for f in meta["frames"]], "meta": meta}


@pytest.fixture()
def client(server):
    with Client(server.http) as c:
        yield c
