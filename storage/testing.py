"""Real servers for the tests and benchmarks: moto's standalone S3-compatible server as its own
process on 127.0.0.1 (its state lives in memory: a restarted server starts empty)."""

import socket
import subprocess
import sys
import time
import urllib.request

__all__ = ["free_port", "start_s3_server", "stop_process", "S3_ENV"]

#: Credentials the loopback server accepts (any non-empty pair); tests and benches put them in the
#: environment, where the code under test reads them like real ones.
S3_ENV = {"AWS_ACCESS_KEY_ID": "AKIDLOOPBACKTEST0001", "AWS_SECRET_ACCESS_KEY": "loopback-secret-Zq9xW3vT7",
          "AWS_DEFAULT_REGION": "us-east-1"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_s3_server(port: int | None = None, timeout_s: float = 60.0):
    """Start moto's server on 127.0.0.1 (``port`` or a free one); returns (process, endpoint URL)."""
    port = port or free_port()
    proc = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            urllib.request.urlopen(url + "/moto-api/", timeout=2)
            return proc, url
        except Exception:
            if proc.poll() is not None or time.monotonic() > deadline:
                proc.kill()
                raise RuntimeError(f"moto server did not start on {url}")
            time.sleep(0.2)


def stop_process(proc) -> None:
    """End a process the caller started (by its handle: never anything else)."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
