"""A Ray head of the test's own: token auth, its own temp dir, and a free port for every listener.

Ray's fixed default ports (the dashboard agent's 52365 above all) belong to whichever cluster took
them first: a second head on the same machine then has no job agent and refuses every job
("No available agent to submit job"), so each head started here names all of its ports.
"""

import os
import secrets
import signal
import socket
import subprocess
import sys
from contextlib import closing
from pathlib import Path

RAY = str(Path(sys.executable).with_name("ray"))


def free_port() -> int:
    with closing(socket.socket()) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def token_auth_env(root: Path) -> dict[str, str]:
    """The environment of a head and of its clients: a fresh token, and the venv's `python` first."""
    token = root / "auth_token"
    token.write_text(secrets.token_hex(32))
    venv_bin = str(Path(sys.executable).parent)
    return {**os.environ, "RAY_AUTH_TOKEN_PATH": str(token), "RAY_AUTH_MODE": "token",
            "PATH": os.pathsep.join([venv_bin, os.environ.get("PATH", "")])}


def head_command(temp_dir: Path, num_cpus: int, gcs_port: int, dashboard_port: int) -> list[str]:
    return [RAY, "start", "--head", "--block", f"--num-cpus={num_cpus}", "--node-ip-address=127.0.0.1",
            f"--port={gcs_port}", "--dashboard-host=127.0.0.1", f"--dashboard-port={dashboard_port}",
            "--include-dashboard=true", f"--metrics-export-port={free_port()}",
            f"--dashboard-agent-listen-port={free_port()}", f"--dashboard-agent-grpc-port={free_port()}",
            f"--runtime-env-agent-port={free_port()}", f"--ray-client-server-port={free_port()}",
            f"--node-manager-port={free_port()}", f"--object-manager-port={free_port()}",
            f"--temp-dir={temp_dir}", "--disable-usage-stats"]


def stop_group(process: subprocess.Popen, grace: float = 60.0) -> None:
    """End a process we started and its children (it leads its own session); never `ray stop`, which
    would stop every Ray cluster on the machine."""
    if process.poll() is None:
        os.killpg(process.pid, signal.SIGTERM)
        try:
            process.wait(timeout=grace)
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()
