"""Running the sets of a plan: in one process, on a local process pool or as Ray tasks; a set
that raises or whose worker dies is retried, then recorded as failed, and the run goes on."""

from __future__ import annotations

import multiprocessing as mp
import signal
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any

import torch

from core.errors import DataError
from core.kernels.allocator import keep_freed_memory
from episurf_viz.eval.detection_rows import GroupDetections
from episurf_viz.eval.report import scene_command, summarize, write_variant_csvs
from episurf_viz.eval.resume import EvalPlan, PartialWriter
from episurf_viz.eval.sets import SetEvaluator, Unit, set_id
from episurf_viz.eval.settings import EvalSettings, code_fingerprint

Progress = Callable[[int, int, int], None]
"""``progress(done, total, failed)``: called after every set (and once before the first)."""
Keep = Callable[[dict], None]
"""Takes a worker's answer for one set (a record, or ``{"set", "failed"}``)."""
Fail = Callable[[str, str], None]
"""Records a set (by id) as failed for good, with the reason."""


_WORKER: SetEvaluator | None = None

#: A detection's share of a view group's work, in 4-view instance sets: SurfEmb on its crop and
#: two multi-view refinements, ~7-8 s against ~21 s per set on one thread (sample scenes).
DETECTION_WEIGHT = 1 / 3


def heaviest_first(units: list[Unit]) -> list[Unit]:
    """``units`` in the order a pool starts them: the heaviest first (longest processing
    time first), so that a run does not end on one worker busy with a view group's
    detections (~7 sets' work) while the others idle. An instance set weighs its views / 4, a
    view group's detections :data:`DETECTION_WEIGHT` each; ties keep their order. Only the
    order of the work changes: results are reported in the plan's order."""

    def weight(u: Unit) -> float:
        if isinstance(u, GroupDetections):
            return DETECTION_WEIGHT * len(u.indices)
        return len(u.im_ids) / 4

    return sorted(units, key=weight, reverse=True)


def _init_worker(settings: EvalSettings, threads: int = 1) -> None:
    """This process's evaluator (``_WORKER``), on ``threads`` torch threads, with freed memory
    kept for reuse (:func:`core.kernels.allocator.keep_freed_memory`)."""
    global _WORKER
    keep_freed_memory()
    torch.set_num_threads(threads)
    _WORKER = SetEvaluator(settings)


def _init_pool_worker(settings: EvalSettings, threads: int = 1) -> None:
    """A pool worker: Ctrl+C is the parent's to handle (it stops the pool); then
    :func:`_init_worker`."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _init_worker(settings, threads)


def _one_line(e: BaseException) -> str:
    """An exception as one line: its type and message, at most 300 characters."""
    text = " ".join(str(e).split()) or "(no message)"
    return f"{type(e).__name__}: {text}"[:300]


def _work(inst: Unit) -> dict:
    """One set's result, or ``{"set": id, "failed": reason}`` after two tries (an exception
    in one set never ends the run)."""
    reason = ""
    for _ in range(2):
        try:
            return _WORKER.run(inst)
        except Exception as e:  # noqa: BLE001 (recorded with its reason, the run goes on)
            reason = _one_line(e)
    return {"set": set_id(inst), "failed": reason}


def _ray_work(settings: EvalSettings, threads: int, inst: Unit) -> dict:
    """A Ray task: one set, in a worker process that keeps its evaluator between tasks. A
    worker that runs other code than the driver (another checkout on a cluster machine) fails
    the set with that reason instead of computing other code's numbers."""
    mine = code_fingerprint()[0]
    if mine != settings.code:
        import socket

        return {
            "set": set_id(inst),
            "failed": f"the Ray worker on {socket.gethostname()} runs other code (fingerprint "
            f"{mine}, the driver's {settings.code}): install the same checkout everywhere",
        }
    if _WORKER is None or _WORKER.s != settings:
        _init_worker(settings, threads)
    return _work(inst)


def run_eval(
    settings: EvalSettings,
    plan: EvalPlan,
    workers: int = 1,
    progress: Progress | None = None,
    threads: int = 1,
    ray: str | None = None,
) -> tuple[dict[str, Any], list[dict]]:
    """Evaluate the sets of ``plan`` (:func:`~episurf_viz.eval.resume.plan_eval`); returns the
    summary (also what ``--json`` writes) and every finished set's record (what ``--records``
    writes, one per set in the plan's order, failed ones left out). ``threads``: torch CPU
    threads per worker (the caller keeps workers x threads within the cores).

    Backends: one process (``workers`` 1), a local process pool (``workers`` > 1, at most one
    per set to compute), or Ray tasks (``ray``: ``"local"`` starts a local Ray instance with
    ``workers x threads`` CPUs, any other value is the address of a running cluster, e.g.
    ``"auto"`` or ``"10.0.0.1:6379"``). A set that raises is tried twice, a set whose worker
    dies is retried once; after that it is recorded in ``summary["failed"]`` (set, reason,
    the command that reproduces it) and the run goes on. ``progress(done, total, failed)``
    after every set.

    Sets of ``plan.done`` are not computed again (``summary["sets_resumed"]`` counts them).
    Every finished set is appended to ``plan.partial`` (created at the first one; removed
    first when ``plan.fresh``); failed sets are not kept there, so a resumed run tries them
    again. The results files are written at the end (``summary["results_files"]``); the
    partial file stays: :func:`~episurf_viz.eval.resume.finish_partial` removes it once the
    caller has written everything else."""
    todo = [s for s in plan.sets if set_id(s) not in plan.done]
    writer = PartialWriter(plan.partial, settings)
    tally = _Tally(settings, plan, writer, progress)
    tally.report()
    if plan.partial is not None and plan.fresh:
        plan.partial.unlink(missing_ok=True)
    try:
        if ray is not None:
            _run_ray(todo, settings, workers, threads, ray, tally.keep, tally.fail)
        elif workers <= 1 or len(todo) <= 1:
            _init_worker(settings, threads)
            for s in todo:
                tally.keep(_work(s))
        else:
            _run_pool(todo, settings, min(workers, len(todo)), threads, tally.keep, tally.fail)
    finally:
        writer.close()
    return _finish(settings, plan, tally, resumed=len(plan.sets) - len(todo))


class _Tally:
    """The finished and the failed sets of a run, reported to ``progress`` as they come and
    the finished ones appended to the partial file (``writer``)."""

    def __init__(
        self,
        settings: EvalSettings,
        plan: EvalPlan,
        writer: PartialWriter,
        progress: Progress | None,
    ) -> None:
        self.settings, self.sets, self.writer, self.progress = settings, plan.sets, writer, progress
        self.done: dict[str, dict] = dict(plan.done)
        self.failed: dict[str, dict] = {}
        self.by_id = {set_id(s): s for s in plan.sets}

    def report(self) -> None:
        """``progress`` with the counts so far (the plan's sets that are done, and failed)."""
        if self.progress:
            done = len([s for s in self.sets if set_id(s) in self.done])
            self.progress(done, len(self.sets), len(self.failed))

    def fail(self, sid: str, reason: str) -> None:
        """A set that failed for good: its reason and the command that reproduces it."""
        command = scene_command(self.by_id[sid], self.settings)
        self.failed[sid] = {"set": sid, "reason": reason, "command": command}
        self.report()

    def keep(self, result: dict) -> None:
        """A worker's answer: a finished set's record, or ``{"set", "failed"}``."""
        if "failed" in result:
            self.fail(result["set"], result["failed"])
            return
        self.done[result["set"]] = result
        self.writer.append(result)
        self.report()


def _finish(
    settings: EvalSettings, plan: EvalPlan, tally: _Tally, resumed: int
) -> tuple[dict[str, Any], list[dict]]:
    """The summary and the records of a run whose sets are all done or failed; writes the
    results files. DataError if every set failed."""
    sets = plan.sets
    results = [tally.done[set_id(s)] for s in sets if set_id(s) in tally.done]
    failures = [tally.failed[set_id(s)] for s in sets if set_id(s) in tally.failed]
    if not results:
        first = failures[0]
        raise DataError(
            f"every one of the {len(sets)} sets failed; set {first['set']}: {first['reason']} "
            f"(reproduce: {first['command']})"
        )
    summary = summarize(results, settings)
    summary["failed"] = failures
    summary["sets_resumed"] = resumed
    paths = []
    if plan.out_csv is not None:
        paths = write_variant_csvs(results, plan.out_csv, settings.variants)
    summary["results_files"] = [str(p) for p in paths]
    return summary, results


def _stop_pool(pool: ProcessPoolExecutor) -> None:
    """Ctrl+C or SIGTERM during a pool run: end the workers now (not after their sets) and
    drop the queued sets. ``_processes`` is the executor's own table of its workers."""
    for proc in list((getattr(pool, "_processes", None) or {}).values()):
        proc.terminate()
    pool.shutdown(wait=False, cancel_futures=True)


def _run_pool(
    todo: list[Unit],
    settings: EvalSettings,
    workers: int,
    threads: int,
    keep: Keep,
    fail: Fail,
) -> None:
    """Sets on a process pool. If a worker dies (the pool breaks), the sets it left unfinished
    are run again, each in a pool of its own, so the one that kills its worker twice is
    recorded as failed and no other set is lost."""
    from concurrent.futures.process import BrokenProcessPool

    ctx = mp.get_context("spawn")

    def pool_of(n: int) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(
            n, mp_context=ctx, initializer=_init_pool_worker, initargs=(settings, threads)
        )

    broken: list[Unit] = []
    with pool_of(workers) as pool:
        try:
            futures = {pool.submit(_work, s): s for s in heaviest_first(todo)}
            for fut in as_completed(futures):
                try:
                    keep(fut.result())
                except BrokenProcessPool:
                    broken.append(futures[fut])
        except BaseException:
            _stop_pool(pool)
            raise
    for s in broken:
        with pool_of(1) as pool:
            try:
                keep(pool.submit(_work, s).result())
            except BrokenProcessPool:
                fail(set_id(s), "its worker process died twice (killed, or out of memory)")
            except BaseException:
                _stop_pool(pool)
                raise


def _run_ray(
    todo: list[Unit],
    settings: EvalSettings,
    workers: int,
    threads: int,
    address: str,
    keep: Keep,
    fail: Fail,
) -> None:
    """Sets as Ray tasks (see :func:`run_eval`); a task whose worker dies is retried once."""
    try:
        import ray
    except ImportError:
        raise DataError("--ray needs Ray, an optional extra: pip install -e '.[cluster]'") from None
    started = not ray.is_initialized()
    if started:
        opts: dict[str, Any] = dict(
            include_dashboard=False, log_to_driver=False, logging_level="ERROR"
        )
        try:
            if address == "local":
                ray.init(num_cpus=workers * threads, **opts)
            else:
                ray.init(address=address, **opts)
        except (ConnectionError, RuntimeError, ValueError) as e:
            where = "a local Ray instance" if address == "local" else f"Ray at {address}"
            raise DataError(f"--ray: cannot start or reach {where} ({_one_line(e)})") from None
    try:
        task = ray.remote(max_retries=1, num_cpus=threads)(_ray_work)
        refs = {task.remote(settings, threads, s): s for s in heaviest_first(todo)}
        pending = list(refs)
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for ref in ready:
                try:
                    keep(ray.get(ref))
                except ray.exceptions.RayError as e:
                    fail(set_id(refs[ref]), _one_line(e).split("\n")[0])
    finally:
        if started:
            ray.shutdown()
