"""Where independent jobs run: the `Executor` interface, its local engines and Dask distributed.

The batch (`deltasim.batch`), the report's figure phase and the campaigns (`deltasim.campaign`)
only ever call ``executor.map_unordered(fn, jobs)``. Anything that satisfies the `Executor`
protocol can run them: `SerialExecutor` (in this process), `ProcessExecutor` (a local process
pool) and `DaskExecutor` (a Dask cluster: a `LocalCluster` it starts, or an existing scheduler);
nothing in the scenarios, the closed loop, the batch or the campaign changes with the engine.

The contract an engine must keep:

- `fn` is a module-level function (picklable by reference) and every job and every result is a
  plain picklable value (frozen dataclasses of numbers, strings and paths). Workers share
  nothing with the caller except the file system: a job writes its files under paths it
  carries, and returns a small summary.
- ``close()`` releases the workers; `map_unordered` may be called several times before it.
- ``map_unordered`` yields one result per job, in completion order (the caller sorts; it never
  relies on order). It yields each result as soon as it exists, so progress can be shown.
- `fn` reports expected failures in its result (the batch's `RunOutcome.status`); an
  exception escaping `fn` is a bug or an infrastructure failure. The local engines re-raise
  it from ``map_unordered`` *after* yielding every other result; `DaskExecutor` does the same
  rather than drop the remaining jobs.
- Jobs may run more than once: a distributed engine re-runs the jobs of a worker that died.
  A job must be idempotent (the same result, and the same files, however often it runs).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any, Protocol, TypeVar, runtime_checkable

from deltasim.errors import ConfigError

if TYPE_CHECKING:
    import concurrent.futures

# concurrent.futures and multiprocessing are imported when a pool starts: the command line reads
# `default_jobs` while it builds its parser.

J = TypeVar("J")
R = TypeVar("R")

__all__ = ["WORKER_CONFIG", "DaskExecutor", "Executor", "ProcessExecutor", "SerialExecutor", "default_jobs", "make_executor"]


@runtime_checkable
class Executor(Protocol):
    """Runs independent jobs; the only interface the batch depends on."""

    def map_unordered(self, fn: Callable[[J], R], jobs: Iterable[J]) -> Iterator[R]:
        """Yield ``fn(job)`` for every job, in completion order."""
        ...

    def close(self) -> None:
        """Release the engine's workers (called once the batch and its report are done)."""
        ...


class SerialExecutor:
    """Runs every job in the calling process, one after the other (``--jobs 1``; debugging, tests)."""

    workers = 1

    def map_unordered(self, fn: Callable[[J], R], jobs: Iterable[J]) -> Iterator[R]:
        errors: list[BaseException] = []
        for job in jobs:
            try:
                result = fn(job)
            except Exception as exc:  # keep going; re-raised below, after the others
                errors.append(exc)
                continue
            yield result
        if errors:
            raise errors[0]

    def close(self) -> None:
        """Nothing to release (engines with workers shut them down here)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class ProcessExecutor:
    """A local pool of worker processes (`concurrent.futures.ProcessPoolExecutor`).

    The pool starts at the first `map_unordered` and is reused by the next ones (the batch's runs,
    then the report's figures), so the workers' imports are paid once; `close` (or leaving a
    ``with`` block) shuts it down.

    Parameters
    ----------
    workers
        Number of worker processes (>= 1).
    start_method
        multiprocessing start method; ``"spawn"`` by default, so a worker never inherits the
        parent's MuJoCo, matplotlib or thread state (costs ~1 s of import per worker, once).
    """

    def __init__(self, workers: int, start_method: str = "spawn"):
        if int(workers) < 1:
            raise ConfigError(f"number of worker processes must be >= 1, got {workers!r}")
        self.workers = int(workers)
        self.start_method = start_method
        self._pool: concurrent.futures.ProcessPoolExecutor | None = None

    def _get_pool(self) -> concurrent.futures.ProcessPoolExecutor:
        import concurrent.futures
        import multiprocessing

        if self._pool is None:
            context = multiprocessing.get_context(self.start_method)
            self._pool = concurrent.futures.ProcessPoolExecutor(max_workers=self.workers, mp_context=context,
                                                                initializer=_ignore_interrupts)
        return self._pool

    def map_unordered(self, fn: Callable[[J], R], jobs: Iterable[J]) -> Iterator[R]:
        import concurrent.futures
        import concurrent.futures.process

        jobs = list(jobs)
        if not jobs:
            return
        pool = self._get_pool()
        errors: list[BaseException] = []
        with _interrupts_ignored():  # workers start now: they inherit SIGINT ignored, for their whole start-up
            futures = [pool.submit(_interruptible, fn, job) for job in jobs]
        try:
            for future in concurrent.futures.as_completed(futures):
                exc = future.exception()
                if exc is not None:
                    errors.append(exc)
                    continue
                yield future.result()
        except BaseException as exc:
            for future in futures:
                future.cancel()
            if isinstance(exc, KeyboardInterrupt):
                self._interrupt_workers()  # they stop their runs as the parent would, logs closed as incomplete
            self.close()
            raise
        if any(isinstance(e, concurrent.futures.process.BrokenProcessPool) for e in errors):
            self.close()  # a dead pool cannot be reused; the next call starts a new one
        if errors:
            raise errors[0]

    def _interrupt_workers(self) -> None:
        """Send SIGINT to the workers (Ctrl-C reaches them with the terminal's process group, `timeout -s INT` does not)."""
        import signal

        processes = getattr(self._pool, "_processes", None) or {}
        for process in list(processes.values()):
            try:
                os.kill(process.pid, signal.SIGINT)
            except (OSError, AttributeError, TypeError):
                pass

    def close(self) -> None:
        """Shut the worker processes down (waits for running jobs)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@contextmanager
def _interrupts_ignored() -> Iterator[None]:
    """Ignore SIGINT in this (main) thread for the block; a process started in it inherits that.

    Ctrl-C reaches every process of the terminal's group: a worker still importing would print a
    traceback. Started with SIGINT ignored, it stays quiet until `_interruptible` runs a job.
    """
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def _ignore_interrupts() -> None:
    """Worker initializer: an idle worker ignores SIGINT (the parent reports Ctrl-C, in one line)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _interruptible(fn: Callable[[J], R], job: J) -> R:
    """Run a job with Ctrl-C enabled, so that it stops as it would in the parent (logs closed as
    incomplete). A SIGTERM during the job stops it the same way, and then ends the worker as
    SIGTERM would have (a terminated pool's worker does not outlive it)."""
    import signal

    terminated: list[int] = []

    def noted(signum, frame):
        if signum == signal.SIGTERM:
            terminated.append(signum)

    def interrupted(signum, frame):
        # One interrupt per job: a second one (Ctrl-C's, then the parent's forwarding it) must not
        # cut short the clean-up the first started (closing the log as incomplete). A Python handler
        # rather than SIG_IGN: a signal already caught but not yet handled would otherwise raise
        # "signal ignored due to race condition" in the middle of that clean-up.
        signal.signal(signal.SIGINT, noted)
        signal.signal(signal.SIGTERM, noted)
        noted(signum, frame)
        raise KeyboardInterrupt

    signal.signal(signal.SIGINT, interrupted)
    signal.signal(signal.SIGTERM, interrupted)
    try:
        return fn(job)
    finally:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        if terminated:
            os.kill(os.getpid(), signal.SIGTERM)


def default_jobs() -> int:
    """Worker processes by default: the CPUs this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


MAX_WORKERS_PER_CPU = 4
"""Local worker processes are capped at this many per CPU: each is a Python process of about
200 MB with a dozen open files, and workers beyond the CPUs only wait for them."""


def check_local_workers(n: int, option: str = "--jobs") -> int:
    """`n` if that many local worker processes make sense here, else `ConfigError` with the cap and why."""
    cap = MAX_WORKERS_PER_CPU * default_jobs()
    if n < 1:
        raise ConfigError(f"{option} must be >= 1, got {n}")
    if n > cap:
        raise ConfigError(f"{option} {n}: at most {cap} local worker processes here ({MAX_WORKERS_PER_CPU} per CPU, "
                          f"{default_jobs()} CPUs): each is a Python process of about 200 MB and more than the CPUs only wait")
    return n


def make_executor(jobs: int | None) -> Executor:
    """`SerialExecutor` for one job, else a `ProcessExecutor` with `jobs` workers (None: all CPUs)."""
    jobs = default_jobs() if jobs is None else check_local_workers(int(jobs))
    return SerialExecutor() if jobs == 1 else ProcessExecutor(jobs)


WORKER_CONFIG = {
    "distributed.worker.profile.enabled": False,
    # Dask's default also sets MALLOC_TRIM_THRESHOLD_=65536 in the workers (to hand freed memory back
    # to the system sooner); a process pool's workers leave glibc's default. With it, a task's own
    # thread took 6-22 % more CPU than in the pool (scripts/bench.py section 10 and a thread-time
    # A/B on this noisy machine); without it Dask's wall-time overhead measured +3.5 and +6.8 %
    # against +9.2 and +12.2 % before. A campaign's workers live as long as the campaign.
    "distributed.nanny.pre-spawn-environ": {"OMP_NUM_THREADS": 1, "MKL_NUM_THREADS": 1, "OPENBLAS_NUM_THREADS": 1},
    # The workers' and nannies' periodic callbacks wake their event loops (and take the GIL from
    # the task) 50 times a second to time the loop, 10 times to read the memory, twice for the
    # dashboard's monitor; once a second (or two) is plenty for tasks of seconds to minutes.
    "distributed.admin.tick.interval": "1s",
    "distributed.worker.memory.monitor-interval": "1s",
    "distributed.admin.system-monitor.interval": "2s",
}
"""Dask configuration of the workers deltasim starts; for workers started by hand the same is
``DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED=False``, ``DASK_DISTRIBUTED__ADMIN__TICK__INTERVAL=1s`` and so on
in their environment (docs/cluster.md)."""


class DaskExecutor:
    """Jobs on a Dask distributed cluster: an existing one (`scheduler`), or a `LocalCluster` it starts.

    Without `scheduler` it starts a local cluster of `workers` processes (default: the CPUs this
    process may use), one thread each, on 127.0.0.1, without a dashboard unless
    `dashboard_address` is given, its workers' scratch space in `local_directory` (default:
    Dask's, in the system temp folder), and stops it in `close`. With `scheduler`
    (``tcp://HOST:PORT``) it connects to that cluster and leaves it running; its workers must
    have this version of deltasim installed (checked when connecting) and see the files the jobs
    name (trajectory and plug-in files, and for ``deltasim batch`` the output folder).

    Every job is submitted with its own key (``<job.key or fn name>-<token>-<i>``) and
    ``pure=False``: two equal jobs both run (Dask would otherwise merge them). Each result is
    released on the cluster as soon as the caller has handled it (written it: the generator is
    resumed), so a long campaign holds only the results in flight. A worker that dies (killed,
    out of memory) costs a retry of its jobs by the scheduler (up to
    ``distributed.scheduler.allowed-failures`` times, 3 by default), not the whole map; jobs must
    be idempotent.

    Raises
    ------
    MissingExtraError
        If ``distributed`` is not installed (the ``[cluster]`` extra).
    ConfigError
        If the scheduler cannot be reached, its workers lack deltasim or run another version, or
        `workers` < 1.
    """

    def __init__(self, scheduler: str | None = None, workers: int | None = None, dashboard_address: str | None = None,
                 connect_timeout_s: float = 10.0, local_directory: str | os.PathLike | None = None):
        from deltasim.campaign import require

        distributed = require("distributed", "the Dask engine")
        self._cluster: Any = None
        self._client: Any = None
        if scheduler is None:
            n = default_jobs() if workers is None else check_local_workers(int(workers), "--workers")
            if dashboard_address is not None:
                require("bokeh", "the Dask dashboard", install="'bokeh>=3.1'")
            # Without a dashboard the scheduler still serves HTTP (health, metrics): on a free
            # loopback port, not on 8787 where another cluster may be.
            # Its logs only from CRITICAL up: on Ctrl-C the workers' cancelled tasks and the nannies'
            # "still alive, killing" would print pages of warnings for an expected stop, and a task whose
            # workers all died is reported by the caller (one line), not by the scheduler's log. The workers'
            # statistical profiler (a stack sample every 10 ms) is off: with it the tasks took 11 %
            # more CPU time than in a process pool, without it 0-6 % (scripts/bench.py, section 10).
            import dask

            config = dict(WORKER_CONFIG)
            if local_directory is not None:  # Dask's lock files and spill space too, not only the workers'
                config["temporary-directory"] = os.fspath(local_directory)
            with dask.config.set(config):
                self._cluster = distributed.LocalCluster(
                    n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1", silence_logs=logging.CRITICAL,
                    dashboard_address=dashboard_address, local_directory=None if local_directory is None else os.fspath(local_directory),
                    scheduler_kwargs={} if dashboard_address is not None else {"dashboard": False, "dashboard_address": "127.0.0.1:0"},
                )
            self._client = distributed.Client(self._cluster)
        else:
            if workers is not None:
                raise ConfigError("--workers is for the local cluster; an existing cluster (--scheduler) has its own workers")
            try:
                self._client = distributed.Client(scheduler, timeout=f"{connect_timeout_s}s")
            except (OSError, TimeoutError, ValueError) as exc:
                raise ConfigError(f"cannot connect to the Dask scheduler {scheduler}: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from None
            self._check_workers()
        self.scheduler_address: str = self._client.scheduler.address

    def _check_workers(self) -> None:
        """Every worker has deltasim, of this version (else jobs would fail, or differ, on it)."""
        from deltasim import __version__

        try:
            versions = self._client.run(_deltasim_version)
        except Exception as exc:  # a worker that cannot even import deltasim
            address = self._client.scheduler.address
            self.close()
            raise ConfigError(f"the Dask workers of {address} cannot run deltasim: "
                              f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}") from None
        other = {address: v for address, v in versions.items() if v != __version__}
        if other:
            self.close()
            address, version = next(iter(other.items()))
            raise ConfigError(f"Dask worker {address} runs deltasim {version}, this is {__version__}: install the same version on every worker")

    @property
    def workers(self) -> int:
        """Workers the scheduler has now."""
        return len(self._client.scheduler_info(n_workers=-1).get("workers", {}))

    @property
    def dashboard_link(self) -> str | None:
        """The dashboard's address if the scheduler serves one (bokeh installed there, and asked for)."""
        try:
            served = self._client.run_on_scheduler(_scheduler_has_dashboard)
        except Exception:  # only informative
            return None
        return self._client.dashboard_link if served else None

    def map_unordered(self, fn: Callable[[J], R], jobs: Iterable[J]) -> Iterator[R]:
        import uuid

        from distributed import as_completed

        jobs = list(jobs)
        if not jobs:
            return
        token = uuid.uuid4().hex[:12]
        futures = {}
        for i, job in enumerate(jobs):
            key = f"{getattr(job, 'key', None) or getattr(fn, '__name__', 'job')}-{token}-{i}"
            futures[key] = self._client.submit(fn, job, key=key, pure=False)
        errors: list[BaseException] = []
        try:
            for future in as_completed(list(futures.values())):
                futures.pop(future.key, None)
                if future.status == "error":
                    errors.append(future.exception())
                    future.release()
                    continue
                result = future.result()
                try:
                    yield result  # the caller writes it ...
                finally:
                    future.release()  # ... then the cluster forgets it
                del future, result
        except BaseException:
            for future in futures.values():
                future.cancel()
            raise
        if errors:
            raise errors[0]

    def close(self) -> None:
        """Disconnect; stop the local cluster if this executor started it."""
        client, self._client = getattr(self, "_client", None), None
        if client is not None:
            client.close()
        if self._cluster is not None:
            self._cluster.close()
            self._cluster = None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _deltasim_version() -> str:
    """Run on each worker: the deltasim it imports."""
    from deltasim import __version__

    return __version__


def _scheduler_has_dashboard(dask_scheduler=None) -> bool:
    """Run on the scheduler: True if it serves the bokeh dashboard (not only its plain HTTP routes)."""
    return bool(getattr(getattr(dask_scheduler, "http_application", None), "applications", None))
