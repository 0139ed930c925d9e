"""A real PostgreSQL server for the tests: initdb + pg_ctl on a temp data folder, a loopback port, the
socket inside the folder, stopped afterwards.

The server binaries are found on PATH, in /usr/lib/postgresql/*/bin (Debian) or via pg_config; when
none is there the tests that need it skip and say so (`.ci/run` installs Debian's postgresql).
initdb refuses to run as root: as root, the folder belongs to the `postgres` user and every server
command runs as that user (runuser). Each test gets its own fresh database (``fresh_db``).
"""
from __future__ import annotations

import glob
import os
import shutil
import socket
import subprocess
import tempfile
import uuid
from pathlib import Path
from typing import List, Optional

import pytest


def server_bindir() -> Optional[str]:
    """The folder with initdb / pg_ctl / postgres, or None."""
    cands = []
    if shutil.which("initdb") and shutil.which("pg_ctl"):
        cands.append(str(Path(shutil.which("initdb")).parent))
    cands += sorted(glob.glob("/usr/lib/postgresql/*/bin"), key=lambda p: int(Path(p).parent.name)
                    if Path(p).parent.name.isdigit() else 0, reverse=True)
    if shutil.which("pg_config"):
        r = subprocess.run(["pg_config", "--bindir"], capture_output=True, text=True)
        if r.returncode == 0:
            cands.append(r.stdout.strip())
    for c in cands:
        if all(os.access(os.path.join(c, b), os.X_OK) for b in ("initdb", "pg_ctl", "postgres")):
            return c
    return None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class PgServer:
    """One throwaway PostgreSQL server (user ``objcd``, trust auth on loopback)."""

    USER = "objcd"

    def __init__(self, bindir: str) -> None:
        self.bindir = bindir
        self.root = Path(tempfile.mkdtemp(prefix="objcd-pg-"))
        self.data, self.sock, self.log = self.root / "data", self.root / "sock", self.root / "server.log"
        self.port = _free_port()
        self.as_postgres = os.geteuid() == 0
        self.started = False

    def _run(self, args: List[str], timeout: float = 120) -> subprocess.CompletedProcess:
        cmd = [os.path.join(self.bindir, args[0])] + args[1:]
        if self.as_postgres:
            cmd = ["runuser", "-u", "postgres", "--"] + cmd
        return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=str(self.root))

    def start(self) -> None:
        self.sock.mkdir()
        if self.as_postgres:
            shutil.chown(self.root, "postgres", "postgres")
            shutil.chown(self.sock, "postgres", "postgres")
            os.chmod(self.root, 0o700)
        r = self._run(["initdb", "-D", str(self.data), "-U", self.USER, "-A", "trust", "-E", "UTF8",
                       "--locale=C", "--no-sync"])
        if r.returncode != 0:
            raise RuntimeError(f"initdb failed: {r.stderr.strip()[-800:]}")
        opts = (f"-p {self.port} -k {self.sock} -c listen_addresses=127.0.0.1 -c fsync=off "
                f"-c full_page_writes=off -c shared_buffers=32MB -c max_connections=40")
        r = self._run(["pg_ctl", "-D", str(self.data), "-l", str(self.log), "-o", opts, "-w", "-t", "90", "start"])
        if r.returncode != 0:
            log = self.log.read_text()[-1500:] if self.log.exists() else ""
            raise RuntimeError(f"pg_ctl start failed: {r.stderr.strip()[-800:]} {log}")
        self.started = True

    def url(self, db: str = "postgres") -> str:
        return f"postgresql://{self.USER}@127.0.0.1:{self.port}/{db}"

    def fresh_db(self) -> str:
        """A new empty database; its URL."""
        import psycopg

        name = "t_" + uuid.uuid4().hex[:12]
        with psycopg.connect(self.url(), autocommit=True) as con:
            con.execute(f"CREATE DATABASE {name}")
        return self.url(name)

    def stop(self) -> None:
        if self.started:
            self._run(["pg_ctl", "-D", str(self.data), "-m", "fast", "-w", "stop"])
            self.started = False
        shutil.rmtree(self.root, ignore_errors=True)


@pytest.fixture(scope="session")
def pg_server():
    """A running server for the session (skips, with the reason, only when no server binary exists)."""
    bindir = server_bindir()
    if bindir is None:
        pytest.skip("no PostgreSQL server binaries (initdb, pg_ctl, postgres) on PATH, in "
                    "/usr/lib/postgresql/*/bin or from pg_config; install Debian's postgresql (.ci/run does)")
    pytest.importorskip("psycopg", reason="psycopg 3 is not installed (requirements.txt pins it)")
    srv = PgServer(bindir)
    try:
        srv.start()
        yield srv
    finally:
        srv.stop()
