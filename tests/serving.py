"""Helpers for the tests that run ``python -m app serve`` in a subprocess."""

from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path


def serve_command(port: int, viser_port: int, data: Path) -> list[str]:
    """The command line of a demo server on the given ports and data folder."""
    ports = ["--port", str(port), "--viser-port", str(viser_port)]
    return [sys.executable, "-m", "app", "serve", *ports, "--data", str(data)]


def stop_server(proc: subprocess.Popen[bytes]) -> None:
    """Stop a server the way a user does (Ctrl-C), and kill it if it does not end within 20 s."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
