"""Running keyframes: one keyframe's Deformer run in any process (:func:`run_keyframe`), and a
grid of them on an executor (:func:`run_jobs`), with Ctrl-C handled so that finished keyframes
are kept, running ones checkpoint, and no worker outlives the command."""
from __future__ import annotations

import contextlib
import os
import sys
import time
import warnings
from collections.abc import Callable
from concurrent.futures import Executor, as_completed
from pathlib import Path

import numpy as np

from meshup_nb.concepts import Concept
from meshup_nb.deform import DeformConfig, Deformer
from meshup_nb.fileio import atomic_path
from meshup_nb.keyframes.manifest import file_sha256, keyframe_file
from meshup_nb.registry import load_denoiser, resolve_dtype, restore_loaders

__all__ = ["run_jobs", "run_keyframe"]

_STOP = None  # in the workers of run_jobs's own pool: the event set when the run is interrupted


def _init_worker(stop) -> None:
    """Pool workers ignore Ctrl-C while idle (no traceback per worker); a running Deformer takes
    SIGINT itself, finishes its step and saves its checkpoint. ``stop`` tells them the parent was
    interrupted, also when the SIGINT reached the parent alone (``kill -INT``)."""
    import signal

    global _STOP
    _STOP = stop
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _stopping() -> bool:
    return _STOP is not None and _STOP.is_set()


@contextlib.contextmanager
def _workers_ignore_sigint(active: bool):
    """Ignore SIGINT here while the pool starts its workers (in ``submit``): a spawned worker
    inherits that, so a Ctrl-C while it is still importing gives no traceback. The parent's own
    handler is back before it waits for results. Also used for the few steps of winding the pool
    down that a further Ctrl-C must not cut short."""
    import signal
    import threading

    if not active or threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def _wind_down(executor, futures, progress: bool) -> None:
    """After a Ctrl-C, shut our own pool down: queued keyframes skip themselves (the stop event is
    set), running ones save their checkpoint at their step boundary. A second
    Ctrl-C ends the workers at once, so none is left running after the command."""
    from concurrent.futures import wait

    if progress:
        print("interrupted: the running keyframes stop after their current step and save a checkpoint "
              "(Ctrl-C again to end them at once)", file=sys.stderr, flush=True)
    try:
        wait(futures)
        executor.shutdown(wait=True)
    except KeyboardInterrupt:
        with _workers_ignore_sigint(True):
            _end_workers(executor)
        raise


def _end_workers(executor) -> None:
    if hasattr(executor, "terminate_workers"):  # Python >= 3.14
        executor.terminate_workers()
    else:
        processes = list((getattr(executor, "_processes", None) or {}).values())
        for process in processes:
            process.terminate()
        for process in processes:
            process.join()
    executor.shutdown(wait=True)


def run_keyframe(job: dict) -> dict:
    """Run one keyframe (in any process or on any Dask worker) and write it atomically.

    job : dict(source=Mesh, concepts=[...], weights=[...], config=dict, denoiser=str, device=str,
    dtype=str, folder=str, index=int, threads=int|None, loaders=registry.registered_loaders()).
    Resumes from the keyframe's own checkpoint.
    """
    import torch

    # a keyframe already queued to this worker when the run was interrupted does not start
    if _stopping():
        raise KeyboardInterrupt(f"keyframe {job['index']} not started: the run was interrupted")
    if job.get("threads"):
        torch.set_num_threads(int(job["threads"]))
    restore_loaders(job.get("loaders", {}))  # a spawned worker or Dask process starts with the built-in names
    denoiser = load_denoiser(job["denoiser"], device=job["device"],
                             dtype=resolve_dtype(job.get("dtype", "float32"), job["device"]))
    folder = Path(job["folder"])
    ckpt = folder / f"keyframe_{job['index']:03d}.ckpt.pt"
    t0 = time.perf_counter()
    if ckpt.is_file():
        deformer = Deformer.resume(ckpt, source=job["source"], denoiser=denoiser, device=job["device"])
    else:
        concepts = [Concept.from_dict(c, folder=folder) for c in job["concepts"]]  # learned artifacts by file
        deformer = Deformer(job["source"], concepts, job["weights"], denoiser=denoiser,
                            config=DeformConfig.from_dict(job["config"]), checkpoint=ckpt, device=job["device"])
    if not _stopping():  # the model loads for seconds: the parent may have been interrupted meanwhile
        with warnings.catch_warnings():
            # the KeyboardInterrupt below reports it, and the command prints one line for all keyframes
            warnings.filterwarnings("ignore", message="interrupted at step", category=RuntimeWarning)
            deformer.run(progress=False, callbacks=[lambda *_: not _stopping()])
    if deformer.interrupted or _stopping():  # run() saved the checkpoint either way (when it stepped)
        raise KeyboardInterrupt(f"keyframe {job['index']} interrupted")
    V = deformer.result_vertices(source_units=True).astype(np.float32)
    out = folder / keyframe_file(job["index"])
    with atomic_path(out) as tmp:
        np.save(tmp, V)
    ckpt.unlink(missing_ok=True)
    return dict(index=job["index"], file=out.name, sha256=file_sha256(out), seconds=round(time.perf_counter() - t0, 2),
                metrics=deformer.metrics())


def run_jobs(jobs: list[dict], record: Callable[[dict], None], executor: Executor | None = None, *,
             progress: bool = True) -> None:
    """Run each job with :func:`run_keyframe` on ``executor`` (any concurrent.futures.Executor; a
    ``dask.distributed.Client`` is accepted too; default: a local process pool of one worker per
    two cores), calling ``record(result)`` here as each finishes.

    On Ctrl-C nothing new starts, the keyframes that finished meanwhile are recorded, and the
    running ones stop at their step boundary and keep a checkpoint for the rerun; the
    KeyboardInterrupt is raised again."""
    from tqdm.auto import tqdm

    own = executor is None
    if own:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        context = mp.get_context("spawn")
        stop = context.Event()
        executor = ProcessPoolExecutor(max_workers=max(1, (os.cpu_count() or 2) // 2), mp_context=context,
                                       initializer=_init_worker, initargs=(stop,))
    elif hasattr(executor, "get_executor"):  # dask.distributed.Client
        executor = executor.get_executor()
    futures, recorded = {}, set()

    def finish(future) -> None:
        record(future.result())
        recorded.add(future)

    try:
        with _workers_ignore_sigint(own):
            futures = {executor.submit(run_keyframe, job): job["index"] for job in jobs}
        for future in tqdm(as_completed(futures), total=len(futures), desc="keyframes", disable=not progress):
            finish(future)
    except KeyboardInterrupt:
        if own:
            # the stop event makes queued keyframes end at once; a cancelled future would break the
            # pool's own clean-up (it sets an exception on it) should the workers have to be ended
            with _workers_ignore_sigint(True):  # a second Ctrl-C waits until the pool can be wound down
                stop.set()
                own = False
            _wind_down(executor, futures, progress)
        else:
            for future in futures:
                future.cancel()
        for future in futures:
            if future not in recorded and future.done() and not future.cancelled() and future.exception() is None:
                finish(future)
        raise
    finally:
        if own:
            executor.shutdown()
