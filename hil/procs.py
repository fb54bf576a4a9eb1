"""Child processes of `hil demo`: started with a readiness line, stopped with SIGTERM, always reaped.

Why a READY line: the parent waits on a message from the child (with a timeout), never on a
sleep, and a child that dies before it is ready is reported with its stderr.
"""
from __future__ import annotations

import os
import selectors
import signal
import subprocess
import sys
import time
from typing import Callable, Sequence

from hil.errors import HilError


class ChildProcessError_(HilError):
    """A child process failed to start or died; the message names it and quotes its stderr."""


class Child:
    def __init__(self, name: str, argv: Sequence[str], *, log_path: str, env: dict[str, str] | None = None) -> None:
        self.name = name
        self.argv = list(argv)
        self.log_path = log_path
        # stderr goes to a file: a pipe nobody reads would fill and stall the child
        self._log = open(log_path, "w")
        self.proc = subprocess.Popen(self.argv, stdout=subprocess.PIPE, stderr=self._log, text=True, bufsize=1,
                                     env=env, start_new_session=True)

    @classmethod
    def python(cls, name: str, module: str, args: Sequence[str], *, log_path: str) -> "Child":
        env = dict(os.environ)
        env.setdefault("PYTHONUNBUFFERED", "1")
        return cls(name, [sys.executable, "-m", module, *args], log_path=log_path, env=env)

    def wait_line(self, prefix: str, timeout: float) -> str:
        """Read stdout lines until one starts with prefix; raise if the child exits or time runs out."""
        deadline = time.monotonic() + timeout
        assert self.proc.stdout is not None
        sel = selectors.DefaultSelector()
        sel.register(self.proc.stdout, selectors.EVENT_READ)
        try:
            while True:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise ChildProcessError_(f"{self.name}: not ready after {timeout:.0f} s{self._tail()}")
                if not sel.select(remaining):
                    continue
                line = self.proc.stdout.readline()
                if not line:
                    code = self.proc.wait(timeout=5)
                    raise ChildProcessError_(f"{self.name} exited with code {code} before it was ready{self._tail()}")
                if line.startswith(prefix):
                    return line.strip()
        finally:
            sel.close()

    def stream_lines(self, on_line: Callable[[str], None]) -> int:
        """Pass every stdout line to on_line until the child exits; return its exit code."""
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            on_line(line.rstrip("\n"))
        return self.proc.wait()

    def stop(self, timeout: float = 10.0) -> int:
        """SIGTERM, wait, SIGKILL if it will not go. Idempotent."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=timeout)
        return self.proc.returncode

    def stderr_text(self) -> str:
        self._log.flush()
        try:
            with open(self.log_path) as f:
                return f.read()
        except OSError:
            return ""

    def close(self) -> None:
        self.stop()
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        self._log.close()

    def _tail(self) -> str:
        if self.proc.poll() is None:
            return ""
        text = self.stderr_text().strip().splitlines()[-15:]
        return (":\n    " + "\n    ".join(text)) if text else ""
