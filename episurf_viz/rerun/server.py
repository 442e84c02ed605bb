"""rerun: the web viewer as a child process on 127.0.0.1, serving a recording file or what a
logging stream sends it (:func:`serve_live`), and ports."""

from __future__ import annotations

import atexit
import contextlib
import os
import signal
import socket
import subprocess
import tempfile
import time
from pathlib import Path
from urllib.parse import quote

from core.errors import DataError
from episurf_viz.rerun.binary import disable_analytics, rerun_binary


def port_free(port: int) -> bool:
    """Whether ``port`` can be bound on 127.0.0.1 now."""
    return _port_free(port)


def free_port() -> int:
    """A port that is free on 127.0.0.1 now (asked of the OS)."""
    return _free_port()


def _port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _listening(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.5)
        return s.connect_ex(("127.0.0.1", port)) == 0


class RerunServer:
    """A running ``rerun [FILE] --serve-web`` child (its own process group): without a file
    its gRPC proxy takes a logging stream (``rr.GrpcSink(grpc_url)``) and forwards it to
    every page, late ones included.

    Attributes:
        url: the web viewer page with the recording loaded (http, 127.0.0.1).
        grpc_url: the gRPC proxy the page reads the recording from.
        web_port, grpc_port: the two ports; ``pid``: the child (= its process group id).
        path: the file served (None: a stream's).
    """

    def __init__(self, path: Path | None, web_port: int, grpc_port: int, log_path: Path):
        self.path = path
        self.web_port = web_port
        self.grpc_port = grpc_port
        self.log_path = log_path
        self.grpc_url = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
        self.url = f"http://127.0.0.1:{web_port}/?url={quote(self.grpc_url, safe='')}"
        self._log = open(log_path, "wb")  # noqa: SIM115 (closed in stop)
        cmd = [
            str(rerun_binary()),
            *([str(path)] if path is not None else []),
            "--serve-web",
            "--bind",
            "127.0.0.1",
            "--port",
            str(grpc_port),
            "--web-viewer-port",
            str(web_port),
        ]
        self.proc = subprocess.Popen(
            cmd,
            stdin=subprocess.DEVNULL,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        self.pid = self.proc.pid
        self._stopped = False
        atexit.register(self.stop)

    def wait_ready(self, timeout: float = 30.0) -> None:
        """Wait until both ports listen (DataError, the child stopped, if it exits first or
        ``timeout`` s pass)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            what = self.path if self.path is not None else "a live recording"
            if self.proc.poll() is not None:
                tail = self.log_tail()
                self.stop()
                raise DataError(
                    f"rerun web viewer for {what} exited with code {self.proc.returncode}: {tail}"
                )
            if _listening(self.web_port) and _listening(self.grpc_port):
                return
            time.sleep(0.1)
        self.stop()
        raise DataError(f"rerun web viewer for {what} did not start within {timeout:.0f} s")

    def log_tail(self, n: int = 400) -> str:
        """The end of the child's output (one line)."""
        try:
            text = self.log_path.read_text(errors="replace")
        except OSError:
            return ""
        return " ".join(text.split())[-n:]

    def wait(self) -> int:
        """Block until the child exits (or Ctrl+C, which propagates); its exit code."""
        return self.proc.wait()

    def stop(self) -> None:
        """Terminate the child's whole process group (idempotent); no orphans."""
        if self._stopped:
            return
        self._stopped = True
        for sig, grace in ((signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.pid, sig)
            try:
                self.proc.wait(timeout=grace)
                break
            except subprocess.TimeoutExpired:
                continue
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.pid, signal.SIGKILL)  # stragglers of the group, if any
        self._log.close()
        with contextlib.suppress(OSError):
            self.log_path.unlink()
        atexit.unregister(self.stop)

    def __enter__(self) -> RerunServer:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def serve_recording(path: Path, port: int = 9090, timeout: float = 30.0) -> RerunServer:
    """Serve a recording in the rerun web viewer on 127.0.0.1.

    Args:
        path: the ``.rrd`` file.
        port: the web page's port (0 = any free port); the gRPC port is any free port.
        timeout: seconds to wait for both ports to listen.

    Returns:
        a :class:`RerunServer` with ``.url``, ``.wait()`` and ``.stop()``.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: no such file")
    return _serve(path.resolve(), port, timeout)


def serve_live(port: int = 9090, timeout: float = 30.0, wait: bool = True) -> RerunServer:
    """The rerun web viewer on 127.0.0.1 for a recording being logged: send it with
    ``rr.GrpcSink(server.grpc_url)`` (:class:`.recording.LiveRecording`); ``port`` and
    ``timeout`` as for :func:`serve_recording`; ``wait=False`` returns at once (call
    ``server.wait_ready()`` before using it)."""
    return _serve(None, port, timeout, wait)


def _serve(path: Path | None, port: int, timeout: float, wait: bool = True) -> RerunServer:
    if not 0 <= int(port) <= 65535:
        raise DataError(f"port {port}: expected 0 to 65535 (0: any free port)")
    if port and not _port_free(port):
        raise DataError(f"port {port} on 127.0.0.1 is in use; pick another with --port")
    web_port = port or _free_port()
    grpc_port = _free_port()
    while grpc_port == web_port:
        grpc_port = _free_port()
    disable_analytics()
    fd, log_name = tempfile.mkstemp(prefix="episurf-rerun-", suffix=".log")
    os.close(fd)
    server = RerunServer(path, web_port, grpc_port, Path(log_name))
    if wait:
        server.wait_ready(timeout)
    return server
