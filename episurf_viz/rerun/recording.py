"""rerun: writing a recording (atomic, finalised on Ctrl+C) and checking one.

``write_recording`` renders the view model (:mod:`episurf_viz.view`) stage by stage
(:data:`STAGES`, one file per stage in this package) to an ``.rrd`` file with a default
blueprint; :class:`LiveRecording` writes the same while the run is estimated, each stage
when it is done, and streams it to a rerun viewer; ``check_recording`` validates a file
with ``rerun rrd verify``.

The file is written under a temporary name in the target folder and renamed when done.
On Ctrl+C the partial recording is still finalised (footer written, property
``write.complete = false``), renamed to the target and the interrupt re-raised.
Content is deterministic: a fixed recording id derived from the command, seed and
config; no wall-clock columns and no start-time property. The chunk and row ids rerun
assigns still differ between writes, so the bytes differ; the decoded content does not.
Running the rerun binary first runs ``rerun analytics disable`` once per process (the
binary has no environment switch).
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import subprocess
import tempfile
import threading
import uuid
from collections.abc import Callable, Iterator
from datetime import timedelta
from pathlib import Path

import rerun as rr

from core.errors import DataError
from episurf_viz.rerun.binary import disable_analytics, rerun_binary
from episurf_viz.rerun.blueprint import build_blueprint
from episurf_viz.rerun.cameras import log_cameras, log_correspondences, log_masks, log_objects
from episurf_viz.rerun.detections import log_detections
from episurf_viz.rerun.draws import log_draws
from episurf_viz.rerun.hypotheses import log_hypotheses
from episurf_viz.rerun.info import log_info, log_result
from episurf_viz.rerun.refinement import log_refinement
from episurf_viz.rerun.triplets import log_triplets
from episurf_viz.run.scene_run import SceneRun
from episurf_viz.view import RunView, build_view, viewable

APP_ID = "episurf-viz"
RRD_MAGIC = b"RRF"  # the first bytes of every .rrd file ("RRF2" for this rerun)
_ID_NAMESPACE = uuid.UUID("5d3f6c1e-2b7a-4e0c-9a51-8c4f2e7b9d10")

#: the stage loggers, in order; the name after ``log_`` is what ``write.stages`` lists.
STAGES: tuple[Callable[[rr.RecordingStream, RunView], None], ...] = (
    log_info,
    log_detections,
    log_cameras,
    log_masks,
    log_objects,
    log_draws,
    log_correspondences,
    log_triplets,
    log_hypotheses,
    log_refinement,
    log_result,
)


#: when a live recording (:class:`LiveRecording`) can log a stage logger: once the view
#: model's 3D stage named here is ready (:func:`episurf_viz.view.ready_stages`), at once
#: (None: the inputs are enough), or, for a logger not named, once the run is done.
LIVE_STAGE: dict[Callable[[rr.RecordingStream, RunView], None], str | None] = {
    log_detections: None,
    log_cameras: None,
    log_masks: "masks",
    log_draws: "draws",
    log_correspondences: "draws",
    log_triplets: "triplets",
    log_hypotheses: "hypotheses",
}


def recording_id(sr: SceneRun) -> str:
    """The deterministic recording id of a SceneRun (from command, seed and config)."""
    key = json.dumps(
        {"command": sr.command, "seed": sr.config.seed, "config": sr.config.to_dict()},
        sort_keys=True,
    )
    return str(uuid.uuid5(_ID_NAMESPACE, key))


def _open_stream(sr: SceneRun) -> rr.RecordingStream:
    batcher = rr.ChunkBatcherConfig(
        flush_tick=timedelta(days=1), flush_num_bytes=8 << 20, flush_num_rows=4096
    )
    rec = rr.RecordingStream(
        APP_ID, recording_id=recording_id(sr), send_properties=False, batcher_config=batcher
    )
    rec.set_log_time_enabled(False)
    rec.set_log_tick_enabled(False)
    return rec


@contextlib.contextmanager
def _sigint_ignored() -> Iterator[None]:
    """Ignore Ctrl+C and SIGTERM while finalising a file (main thread only; elsewhere a
    no-op): a second signal must not cut the footer or the rename short."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {sig: signal.signal(sig, signal.SIG_IGN) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


def _check_target(path: Path, force: bool) -> None:
    """DataError (one line) unless a recording can be written at ``path``."""
    if path.suffix != ".rrd":
        raise DataError(f"{path}: a rerun recording must end in .rrd")
    if path.is_dir():
        raise DataError(f"{path} is a folder; expected a .rrd file name")
    if path.exists() and not force:
        raise DataError(f"{path} exists; pass --force to overwrite it")
    if not path.parent.is_dir():
        raise DataError(f"{path}: folder {path.parent} does not exist")


def _temp_beside(path: Path) -> Path:
    """An empty temporary file in ``path``'s folder (renamed to ``path`` when done)."""
    try:
        fd, tmp_name = tempfile.mkstemp(
            prefix=f".{path.stem}.", suffix=".partial.rrd", dir=path.parent
        )
    except OSError as e:
        raise DataError(f"{path}: cannot write in folder {path.parent} ({e.strerror})") from None
    os.close(fd)
    return Path(tmp_name)


def write_recording(sr: SceneRun, path: Path, force: bool = False) -> None:
    """Log every stage of ``sr.trace`` to a rerun recording at ``path`` (``.rrd``).

    Refuses to overwrite an existing file unless ``force`` (DataError). Writes to a
    temporary file in the same folder and renames it at the end; on Ctrl+C the partial
    recording is finalised and renamed all the same, then the interrupt is re-raised.
    """
    path = Path(path)
    _check_target(path, force)
    vm = build_view(sr)
    tmp = _temp_beside(path)
    rec = _open_stream(sr)
    written: list[str] = []
    done = interrupted = False
    try:
        rec.save(tmp, default_blueprint=build_blueprint(vm))
        for stage in STAGES:
            stage(rec, vm)
            written.append(stage.__name__.removeprefix("log_"))
        done = True
    except KeyboardInterrupt:
        interrupted = True
        raise
    finally:
        with _sigint_ignored():
            _finish(rec, tmp, path, keep=done or interrupted, complete=done, written=written)


class LiveRecording:
    """A recording written, and streamed to a rerun viewer, while the run is estimated.

    :meth:`update` takes each live view of the run (``SceneRun.live``) and then the
    finished run, and logs every stage logger of :data:`STAGES` as soon as what it shows
    is there (:data:`LIVE_STAGE`); the content, once finished, is what
    :func:`write_recording` writes for the finished run. The file is written under a
    temporary name beside ``path`` and renamed by :meth:`close` (complete or not: its
    ``write`` property says which stages it holds), or removed by :meth:`discard`.

    Attributes:
        path: the target file; ``grpc_url``: the viewer's proxy the stream is sent to too
        (None: the file only); ``written``: the stages logged so far.
    """

    def __init__(self, path: Path, grpc_url: str | None = None, force: bool = False):
        self.path = Path(path)
        _check_target(self.path, force)
        self.grpc_url = grpc_url
        self._tmp = _temp_beside(self.path)
        self._rec: rr.RecordingStream | None = None
        self._lock = threading.Lock()
        self._opening = threading.Lock()
        self.written: list[str] = []
        self._closed = False

    def update(self, sr: SceneRun) -> None:
        """Log the stages that ``sr`` (live or finished) can show and were not logged."""
        with self._lock:
            if self._closed or not viewable(sr):
                return
            vm = build_view(sr)
            with self._opening:  # never a new file after discard() removed it
                if self._closed:
                    return
                if self._rec is None:
                    self._rec = _open_stream(sr)
                    sinks = [rr.FileSink(self._tmp)]
                    if self.grpc_url is not None:
                        sinks.append(rr.GrpcSink(self.grpc_url))
                    self._rec.set_sinks(*sinks, default_blueprint=build_blueprint(vm))
            for stage in STAGES:
                name = stage.__name__.removeprefix("log_")
                needs = LIVE_STAGE.get(stage, "done")
                ready = sr.done or needs is None or needs in vm.stages
                if name not in self.written and ready and not self._closed:
                    stage(self._rec, vm)
                    self.written.append(name)
            self._rec.flush()

    def discard(self) -> None:
        """An interrupted run: remove the file being written, at once (a logger still
        running in another thread finishes into the removed file); nothing is left."""
        with self._opening:
            self._closed = True
            self._tmp.unlink(missing_ok=True)

    def close(self) -> None:
        """Finalise the file (footer, ``write`` property) and rename it to ``path``; an
        update that never came (a run without GT that failed) leaves no file."""
        with self._lock, _sigint_ignored():
            if self._closed:
                return
            self._closed = True
            if self._rec is None:
                self._tmp.unlink(missing_ok=True)
                return
            names = [stage.__name__.removeprefix("log_") for stage in STAGES]
            written = [n for n in names if n in self.written]  # in write_recording's order
            _finish(self._rec, self._tmp, self.path, True, written == names, written)


def _finish(
    rec: rr.RecordingStream, tmp: Path, path: Path, keep: bool, complete: bool, written: list
) -> None:
    """Flush and close the stream (footer), then rename or remove the temporary file."""
    try:
        if keep:
            rec.reset_time()
            status = rr.AnyValues(complete=complete, stages=",".join(written))
            rec.send_property("write", status)
        rec.flush()
    finally:
        rec.disconnect()
        if keep:
            os.replace(tmp, path)
        else:
            tmp.unlink(missing_ok=True)


def _verify_reason(output: str) -> str:
    """The most telling line of ``rerun rrd verify`` output."""
    plain = re.sub(r"\x1b\[[0-9;]*m", "", output)
    lines = [ln.strip() for ln in plain.splitlines() if ln.strip()]
    lines = [ln for ln in lines if " ERROR " not in ln and " WARN " not in ln]
    useful = [ln for ln in lines if "Verification failed" not in ln]
    pick = (useful or lines or ["unknown error"])[-1]
    pick = pick.removeprefix("Error: ")
    return pick if len(pick) <= 200 else pick[:197] + "..."


def check_recording(path: Path) -> None:
    """Raise DataError (one line) unless ``path`` is a complete, valid rerun recording."""
    path = Path(path)
    if not path.exists():
        raise DataError(f"{path}: no such file")
    if not path.is_file():
        raise DataError(f"{path}: not a file")
    if path.suffix != ".rrd":
        raise DataError(f"{path}: not a rerun recording (expected a .rrd file)")
    try:
        with open(path, "rb") as f:
            head = f.read(4)
    except OSError as e:
        raise DataError(f"{path}: cannot read the file ({e.strerror})") from None
    if not head:
        raise DataError(f"{path}: not a valid rerun recording (the file is empty)")
    if not head.startswith(RRD_MAGIC):
        raise DataError(f"{path}: not a valid rerun recording (no rerun file header)")
    disable_analytics()
    try:
        out = subprocess.run(
            [str(rerun_binary()), "rrd", "verify", str(path)],
            capture_output=True,
            text=True,
            timeout=300,
            env={**os.environ, "RUST_LOG": "off"},
        )
    except subprocess.TimeoutExpired as e:
        raise DataError(f"{path}: 'rerun rrd verify' did not finish in {e.timeout} s") from None
    if out.returncode != 0:
        reason = _verify_reason(out.stdout + "\n" + out.stderr)
        raise DataError(f"{path}: not a valid rerun recording ({reason})")
    # `rrd verify` accepts a file with no recording in it (empty, a header only, cut right
    # after the header) and says "0 files verified"
    if not re.search(r"\b1 file verified", out.stdout + out.stderr):
        raise DataError(f"{path}: not a valid rerun recording (it holds no recording data)")
