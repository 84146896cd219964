"""Fixtures: the stubs (generated on import), a real taco-server process and a client.

The server binary is ``$TACO_SERVER_BIN`` (default ``target/release/taco-server`` of the
repository; relative paths are taken from the repository root), started from the repository
root with ``--model models/full.json --listen 127.0.0.1:0``. It needs ``ORT_DYLIB_PATH``;
when unset, the library scripts/test caches in target/ort/ is used.
"""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import tempfile
import threading
from pathlib import Path

import pytest

from taco_client.generate import generate

generate()  # no-op when the stubs are up to date

from taco_client import TacoClient  # noqa: E402

REPO = Path(__file__).resolve().parents[3]
ORT_VERSION = "1.32.0"
DEFAULT_ORT = (
    REPO
    / "target/ort"
    / f"onnxruntime-{ORT_VERSION}"
    / "onnxruntime/capi"
    / f"libonnxruntime.so.{ORT_VERSION}"
)
MODEL = "models/full.json"
START_TIMEOUT_S = 60.0


def server_binary() -> Path:
    p = Path(os.environ.get("TACO_SERVER_BIN", "target/release/taco-server"))
    if not p.is_absolute():
        p = REPO / p
    if not p.is_file():
        pytest.fail(
            f"taco-server binary {p} not found: build it with "
            "`cargo build --release -p taco-server --bin taco-server` or set TACO_SERVER_BIN",
            pytrace=False,
        )
    return p


def server_env() -> dict[str, str]:
    env = dict(os.environ)
    lib = env.get("ORT_DYLIB_PATH") or str(DEFAULT_ORT)
    if not Path(lib).is_file():
        pytest.fail(
            f"ONNX Runtime library {lib} not found: set ORT_DYLIB_PATH or run scripts/test "
            "once (it caches the library in target/ort/)",
            pytrace=False,
        )
    env["ORT_DYLIB_PATH"] = lib
    env.setdefault("RUST_LOG", "info")
    return env


class Server:
    """A taco-server process; ``address`` is what it printed after ``listening on``."""

    def __init__(self, *extra: str, listen: str = "127.0.0.1:0") -> None:
        self._stderr = tempfile.TemporaryFile(mode="w+")
        self.proc = subprocess.Popen(
            [str(server_binary()), "--model", MODEL, "--listen", listen, *extra],
            cwd=REPO,
            env=server_env(),
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=self._stderr,
            text=True,
        )
        lines: queue.Queue[str | None] = queue.Queue()

        def pump() -> None:  # keeps draining stdout so the server never blocks on it
            for line in self.proc.stdout:
                lines.put(line)
            lines.put(None)

        threading.Thread(target=pump, daemon=True).start()
        try:
            while True:
                line = lines.get(timeout=START_TIMEOUT_S)
                if line is None:
                    raise RuntimeError(f"taco-server exited ({self.proc.wait()}) before listening")
                if line.startswith("listening on "):
                    self.address = line.removeprefix("listening on ").strip()
                    break
        except (queue.Empty, RuntimeError) as e:
            self.proc.kill()
            self.proc.wait()
            pytest.fail(f"taco-server did not start: {e!r}\n--- stderr ---\n{self.log()}")

    def log(self) -> str:
        self._stderr.seek(0)
        return self._stderr.read()

    def stop(self, timeout: float = 30.0) -> int:
        """SIGTERM, then the exit code (killed after ``timeout`` s)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired as e:
                self.proc.kill()
                self.proc.wait()
                raise AssertionError(f"taco-server ignored SIGTERM for {timeout} s") from e
        return self.proc.returncode


@pytest.fixture(scope="session")
def server():
    s = Server()
    yield s
    rc = s.stop()
    assert rc == 0, f"taco-server exited with {rc} after SIGTERM\n--- stderr ---\n{s.log()}"


@pytest.fixture(scope="session")
def client(server):
    with TacoClient(server.address, timeout=120.0) as c:
        c.wait_ready(timeout=10.0)
        yield c


@pytest.fixture(scope="session")
def info(client):
    return client.model_info()
