"""Run independent jobs (trainings, sweep trials) in parallel: on Ray, in processes, or inline.

Backends (``run_jobs``):

* ``ray``: Ray tasks with one CPU each; on the cluster at ``address`` (``ray.init(address=...)``)
  or, without one, on a Ray instance started on this machine for the run and stopped after it.
  With a multi-node cluster every node needs phev-ems installed and the output folder at the same
  path (a shared file system).
* ``process``: a pool of ``spawn``-ed processes (JAX does not survive ``fork``), each pinned
  to a CPU of its own when there are no more of them than CPUs (:data:`PIN_WORKERS`).
* ``serial``: one after another in this process.
* ``auto``: ``ray`` when ray is importable or an address is given, else ``process``.

Every job is deterministic given its arguments (all randomness is seeded inside it), so every
backend returns the same numbers.
"""

from __future__ import annotations

import importlib.util
import os
import socket
import sys
import threading
import time
import warnings
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import replace
from multiprocessing import get_context
from pathlib import Path
from typing import Callable

from .errors import InputError

BACKENDS = ("auto", "ray", "process", "serial")


def ray_available() -> bool:
    """Whether ray is installed (without importing it: Ray reads its authentication settings
    from the environment when first imported)."""
    return importlib.util.find_spec("ray") is not None


def choose_backend(backend: str, address: str | None = None) -> str:
    if backend not in BACKENDS:
        raise InputError(f"unknown backend '{backend}' (available: {', '.join(BACKENDS)})")
    if address and backend not in ("auto", "ray"):
        raise InputError(f"--address needs the ray backend, not '{backend}'")
    if backend == "auto":
        backend = "ray" if address or ray_available() else "process"
    if backend == "ray" and not ray_available():
        raise InputError("the ray backend needs ray: pip install 'phev-ems[ray]'")
    return backend


def node_name() -> str:
    """Where this job runs: the Ray node's IP and short id inside a Ray task, else the hostname."""
    ray = sys.modules.get("ray")   # imported by the Ray worker running this job, if any
    if ray is not None and ray.is_initialized():
        ctx = ray.get_runtime_context()
        return f"{ray.util.get_node_ip_address()}/{ctx.get_node_id()[:8]}"
    return socket.gethostname()


CACHE_ENV = "PHEV_EMS_JAX_CACHE"
"""Environment variable: the folder of the persistent JAX compilation cache, or ``off``."""


def compile_cache_dir() -> Path | None:
    """Where compiled programs are kept between processes and runs: ``$PHEV_EMS_JAX_CACHE``, or
    JAX's own ``$JAX_COMPILATION_CACHE_DIR``, or ``~/.cache/phev-ems/jax`` (XDG_CACHE_HOME
    respected); None when ``PHEV_EMS_JAX_CACHE=off``."""
    value = os.environ.get(CACHE_ENV) or os.environ.get("JAX_COMPILATION_CACHE_DIR")
    if value and value.lower() == "off":
        return None
    if value:
        return Path(value)
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "phev-ems" / "jax"


def enable_compile_cache() -> None:
    """Turn on JAX's persistent compilation cache (:func:`compile_cache_dir`) in this process, for
    every program however small: the second seed, worker or run loads a compiled program
    instead of compiling it again (~15 s per training process). Results are the same: the cache
    holds the same executables."""
    where = compile_cache_dir()
    if where is None:
        return
    try:
        where.mkdir(parents=True, exist_ok=True)
    except OSError:
        return      # a read-only home: compile as without the cache
    import jax

    jax.config.update("jax_compilation_cache_dir", str(where))
    # Every program, not only those that compile for over 1 s (JAX's default): a process also
    # compiles many small ones (building the vehicle alone compiles ~50, ~3 s; ~1.3 s loaded).
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


ORPHAN_POLL_S = 1.0
"""How often a worker process checks that the process that started it is still there [s]."""


def exit_with_parent() -> None:
    """In a worker process: end it (``os._exit``) once the process that started it has gone.
    A ``phev-ems sweep``, ``train`` or ``compare`` stopped by SIGTERM or SIGKILL exits without
    shutting its pool down, and its workers would otherwise train on, unseen, for as long as
    their jobs last. What they finished is kept: checkpoints and trial files are written
    atomically, and ``--resume`` continues from them."""
    parent = os.getppid()

    def watch():
        while os.getppid() == parent:
            time.sleep(ORPHAN_POLL_S)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def background_worker_init() -> None:
    """Initializer of a worker process that should only use the CPU others leave idle: the
    lowest scheduling priority (nice 19), and the compilation cache; it ends with its parent
    (:func:`exit_with_parent`)."""
    exit_with_parent()
    try:
        os.nice(19)
    except (AttributeError, OSError):
        pass
    enable_compile_cache()


PIN_WORKERS = True
"""Pin each worker of the process backend to one CPU of this process's set (round robin, when
the workers are 2 or more and no more than the CPUs). Two trainings on a 2-core machine ran at
2,260 + 2,270 env steps/s unpinned and 3,130 + 3,220 pinned: unpinned, the XLA runtime threads
of the two processes contend for both cores. The numbers are the same to the bit (the programs
are the same). A lead job (``run_jobs``'s ``lead``) stays unpinned while it runs, so that it
compiles on every core while the others wait."""

_worker_cpu: int | None = None
"""The CPU of this worker process (None: not pinned; set by :func:`_pinned_worker_init`)."""


def _pinned_worker_init(counter, cpus) -> None:
    """Initializer of a process-backend worker: take the next CPU of ``cpus`` (None: none) by
    the shared ``counter``, and turn on the compilation cache; the worker ends with its parent
    (:func:`exit_with_parent`)."""
    global _worker_cpu
    exit_with_parent()
    if cpus:
        with counter.get_lock():
            i = counter.value
            counter.value += 1
        _worker_cpu = cpus[i % len(cpus)]
    enable_compile_cache()


def _run_pinned(fn: Callable, job, pin: bool):
    """``fn(job)`` in a worker, first pinned to the worker's CPU if ``pin``."""
    if pin and _worker_cpu is not None:
        try:
            os.sched_setaffinity(0, {_worker_cpu})
        except OSError:
            pass
    return fn(job)


def _worker_cpus(n: int) -> list[int] | None:
    """The CPUs to pin ``n`` workers to, or None (not pinned: one worker, more workers than
    CPUs, no affinity on this system, or PIN_WORKERS off)."""
    if not PIN_WORKERS or n < 2 or not hasattr(os, "sched_getaffinity"):
        return None
    cpus = sorted(os.sched_getaffinity(0))
    return cpus if n <= len(cpus) else None


LEAD_POLL_S = 0.25
"""How often :func:`run_jobs` checks whether its first job has compiled its programs [s]."""


def run_jobs(fn: Callable, jobs: list, backend: str = "auto", address: str | None = None,
             max_concurrent: int | None = None, on_result: Callable | None = None,
             lead: Callable[[], bool] | None = None) -> list:
    """``[fn(job) for job in jobs]``, run in parallel on ``backend``; ``on_result(i, result)`` is
    called in this process as each job finishes. ``fn`` must be a module-level function and the
    jobs picklable. ``max_concurrent``: jobs in flight at once (default: the CPU count).

    ``lead``: for jobs that compile the same programs (the seeds of one training), a test of
    whether the first job has compiled them. With the process backend and the persistent
    compilation cache on, the first job then runs alone until ``lead()`` is true (or it ends),
    and the others load its programs from the cache instead of compiling them too; meanwhile
    the idle cores are free for other work (compare's background jobs)."""
    backend = choose_backend(backend, address)
    n = max(1, min(max_concurrent or os.cpu_count() or 1, len(jobs) or 1))
    results = [None] * len(jobs)

    def done(i, r):
        results[i] = r
        if on_result is not None:
            on_result(i, r)

    if backend == "serial" or not jobs:
        for i, job in enumerate(jobs):
            done(i, fn(job))
    elif backend == "process":
        ctx = get_context("spawn")
        with ProcessPoolExecutor(max_workers=n, mp_context=ctx, initializer=_pinned_worker_init,
                                 initargs=(ctx.Value("i", 0), _worker_cpus(n))) as pool:
            futures, rest = {}, 0
            if lead is not None and n > 1 and compile_cache_dir() is not None:
                first = pool.submit(_run_pinned, fn, jobs[0], False)
                futures, rest = {first: 0}, 1
                while not first.done() and not lead():
                    time.sleep(LEAD_POLL_S)
            futures.update({pool.submit(_run_pinned, fn, jobs[i], True): i
                            for i in range(rest, len(jobs))})
            for fut in as_completed(futures):
                done(futures[fut], fut.result())
    else:
        _run_ray(fn, jobs, address, max_concurrent, done)
    return results


def _run_ray(fn, jobs, address, max_concurrent, done):
    """Ray tasks, at most ``max_concurrent`` in flight (default: the cluster's CPUs)."""
    import ray

    started = not ray.is_initialized()
    if started:
        kw = dict(address=address) if address else dict(
            address="local", num_cpus=max_concurrent or os.cpu_count(), include_dashboard=False)
        with warnings.catch_warnings():  # Ray starts its processes with fork + exec: harmless
            warnings.filterwarnings("ignore", "os.fork", RuntimeWarning)
            ray.init(log_to_driver=False, configure_logging=False, **kw)
    n = max_concurrent or max(1, int(ray.cluster_resources().get("CPU", 1)))
    try:
        task = ray.remote(num_cpus=1, max_retries=0)(fn)
        pending, todo = {}, list(enumerate(jobs))
        while todo or pending:
            while todo and len(pending) < n:
                i, job = todo.pop(0)
                pending[task.remote(job)] = i
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                done(pending.pop(ref), ray.get(ref))
    finally:
        if started:
            ray.shutdown()


# --------------------------------------------------------------------------- training seeds


def _train_job(job: dict) -> dict:
    return job["fn"](job["cfg"], job["veh"], Path(job["out"]), job["resume"], progress=False,
                     overwrite=job.get("overwrite", False))


def train_seeds(train_seed, cfg, seeds, out: Path, veh, resume: bool = False,
                max_concurrent: int | None = None, backend: str = "process", progress: bool = True,
                overwrite: bool = False) -> list[dict]:
    """Train every seed of ``cfg`` into ``out/seed_<s>`` in parallel with ``train_seed``
    (rl.train.train_seed, passed in so that this module does not import the agent); returns
    their results in seed order, identical to training them one after another."""
    jobs = [dict(fn=train_seed, cfg=replace(cfg, seed=int(s)), veh=veh,
                 out=str(Path(out) / f"seed_{s}"), resume=resume, overwrite=overwrite)
            for s in seeds]
    t0 = time.perf_counter()

    def report(i, r):
        if progress:
            ev = r["eval"]
            costs = ", ".join(f"SOC0 {s}: {ev[s]['cost_cny']:.2f}" for s in ev)
            print(f"  seed {seeds[i]} trained after {time.perf_counter() - t0:.0f} s "
                  f"(final policy {costs} CNY)", flush=True)

    lead = first_chunk_written(Path(jobs[0]["out"])) if jobs else None
    return run_jobs(_train_job, jobs, backend, None, max_concurrent, report, lead=lead)


def first_chunk_written(folder: Path) -> Callable[[], bool]:
    """``run_jobs``'s ``lead`` for trainings: true once the training in ``folder`` has written
    the metrics of its first chunk from now on (after compiling the training chunk and the
    evaluation, so they are in the compilation cache)."""
    metrics, t_wall = Path(folder) / "metrics.csv", time.time()

    def compiled() -> bool:
        try:
            return metrics.stat().st_mtime >= t_wall
        except OSError:
            return False

    return compiled
