"""What the external-client tests share: the real server (the debug binary) on
ephemeral ports, one per test module."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(os.environ.get("DRIFTLESS_BIN", ROOT / "target" / "debug" / "driftless"))


@pytest.fixture(scope="module")
def server():
    if not BIN.is_file():
        pytest.fail(f"{BIN} is missing: run cargo build first")
    p = subprocess.Popen([str(BIN), "serve", "--grpc", "127.0.0.1:0", "--http", "127.0.0.1:0",
                          "--models", str(ROOT / "models")], stdout=subprocess.PIPE, text=True)
    line = p.stdout.readline()
    grpc = line.split("gRPC on ")[1].split(",")[0].strip()
    http = line.split("HTTP on ")[1].strip()
    yield {"grpc": grpc, "http": http}
    p.terminate()
    p.wait(timeout=30)
