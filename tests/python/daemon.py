"""Runs a real robocsed process on a free loopback port for the Python tests."""

import os
import signal
import subprocess
import tempfile
import time


class Daemon:
    """robocsed in a temporary data folder; `endpoint` is the bound address."""

    def __init__(self, bin_dir: str, *args: str, db: str | None = None):
        self.tmp = tempfile.TemporaryDirectory(prefix="robocse-pytest-")
        self.db = db or os.path.join(self.tmp.name, "db")
        self.log_path = os.path.join(self.tmp.name, "robocsed.log")
        self.args = [os.path.join(bin_dir, "robocsed"), "--db", self.db, "--bind", "tcp://127.0.0.1:*",
                     "--dim", "16", "--epochs", "30", "--publish-every-seconds", "0.1", *args]
        self.proc = None
        self.endpoint = None
        self.metrics_url = None  # with --metrics-bind: http://HOST:PORT/metrics

    def start(self) -> "Daemon":
        self.log = open(self.log_path, "ab")
        self.proc = subprocess.Popen(self.args, stdout=subprocess.PIPE, stderr=self.log)
        line = self.proc.stdout.readline().decode()
        prefix = "robocsed listening on "
        if not line.startswith(prefix):
            raise RuntimeError(f"robocsed did not start: {line!r}; log: {open(self.log_path).read()}")
        self.endpoint = line[len(prefix):].strip()
        if any(a == "--metrics-bind" or a.startswith("--metrics-bind=") for a in self.args):
            line = self.proc.stdout.readline().decode()
            prefix = "robocsed metrics on "
            if not line.startswith(prefix):
                raise RuntimeError(f"robocsed serves no metrics: {line!r}; log: {open(self.log_path).read()}")
            self.metrics_url = line[len(prefix):].strip()
        return self

    def stop(self, sig=signal.SIGTERM) -> int:
        if self.proc and self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                code = self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                code = self.proc.wait()
            self._close()
            return code
        return self.proc.returncode if self.proc else 0

    def kill(self) -> None:
        if self.proc and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self._close()

    def _close(self) -> None:
        if self.proc and self.proc.stdout:
            self.proc.stdout.close()
        if getattr(self, "log", None):
            self.log.close()

    def __enter__(self) -> "Daemon":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.kill()
        self.tmp.cleanup()


def wait_for(predicate, timeout: float = 30.0, interval: float = 0.05):
    """Calls predicate() until it returns a true value, which is returned; None on timeout."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    return None


def wait_model(client, h: str = "mug", r: str = "atLocation"):
    """Queries (h, r, ?) through a robocse_client.Client until the daemon
    serves a model that knows h and r; the reply, or None on timeout."""
    from robocse_client import RobocseError

    def ready():
        try:
            return client.query(h=h, r=r, k=3)
        except RobocseError as e:
            if e.code in ("not_ready", "unknown_entity"):
                return None
            raise
    return wait_for(ready)
