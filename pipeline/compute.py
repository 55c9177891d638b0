"""Where the independent tasks of a stage run: local worker processes or a Ray cluster.

The ``compute`` config group chooses the backend:

``compute=local`` (default)
    joblib's ``loky`` worker processes on this machine; ``compute.n_jobs`` workers (``-1``:
    every core, ``1``: in the calling process, no workers).
``compute=ray``
    Ray tasks on the cluster at ``compute.address`` (``auto``: the cluster this machine belongs
    to, started with ``ray start``; ``ray://host:10001`` or ``host:6379``: a given cluster;
    ``local``: a private single-machine Ray instance started for the run).

:func:`map_tasks` is the one entry point: ``fn(context, task)`` for every task, results returned
in task order whatever the backend, the worker count or the completion order, so outputs built
from them do not depend on where they ran. ``fn`` must be a module-level function (workers
import it by name) and must not print or draw progress bars; the caller keeps the bar and
advances it through ``on_done`` as results arrive.
"""

from __future__ import annotations

import contextlib
import importlib.util
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from types import FrameType
from typing import Any, Generic, TypeVar

from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf

from mcan.errors import ConfigError
from pipeline.config.schema import ComputeConf, Config
from pipeline.errors import STOP_SIGNALS, deferred_in_callback, stop_exception

__all__ = [
    "BACKENDS",
    "LAUNCHERS",
    "LauncherReachable",
    "Shared",
    "check_compute",
    "check_compute_reachable",
    "check_launcher",
    "local_ray_cluster",
    "map_tasks",
    "n_workers",
    "ray_connect",
    "ray_disconnect",
    "shared",
]

log = logging.getLogger("pipeline")

BACKENDS = ("local", "ray")
#: The Hydra launcher plugin (and the library under it) each ``+cluster=`` preset needs.
LAUNCHERS: dict[str, tuple[str, ...]] = {
    "ray": ("hydra_plugins.hydra_ray_launcher", "ray"),
    "slurm": ("hydra_plugins.hydra_submitit_launcher", "submitit"),
    "submitit_local": ("hydra_plugins.hydra_submitit_launcher", "submitit"),
}
_INSTALL = "it is installed by `make install` (pinned in constraints.txt)"
C = TypeVar("C")
T = TypeVar("T")
R = TypeVar("R")


def check_compute(cfg: Config) -> None:
    """Check the ``compute`` group before any stage runs (ConfigError naming key and value)."""
    c = cfg.compute
    if c.backend not in BACKENDS:
        raise ConfigError(f"compute.backend={c.backend!r}: choose one of {list(BACKENDS)} "
                          "(compute=local or compute=ray)")
    if isinstance(c.n_jobs, bool) or not isinstance(c.n_jobs, int) or c.n_jobs == 0 or c.n_jobs < -1:
        raise ConfigError(f"compute.n_jobs={c.n_jobs!r}: must be a positive number of workers, or -1 for every core")
    if not isinstance(c.address, str) or not c.address.strip():
        raise ConfigError(f"compute.address={c.address!r}: give auto, local, host:port or ray://host:port")
    if not c.cpus_per_task > 0:
        raise ConfigError(f"compute.cpus_per_task={c.cpus_per_task!r}: must be > 0")
    if c.backend == "ray" and importlib.util.find_spec("ray") is None:
        raise ConfigError(f"compute.backend=ray needs Ray, which is not installed here; {_INSTALL}")


def check_launcher(args: Sequence[str], launchers: dict[str, tuple[str, ...]] | None = None) -> None:
    """A ``+cluster=<preset>`` among the command-line ``args`` has its launcher installed.

    Raises
    ------
    ConfigError
        Naming the preset, the missing module and the install step (``make install``).
    """
    table = LAUNCHERS if launchers is None else launchers
    for arg in args:
        key, _, name = arg.lstrip("+~").partition("=")
        if key != "cluster" or name not in table:
            continue
        for module in table[name]:
            try:
                found = importlib.util.find_spec(module) is not None
            except ModuleNotFoundError:
                found = False
            if not found:
                raise ConfigError(f"+cluster={name} needs the Python module {module}, which is not installed here; "
                                  f"{_INSTALL}")


def n_workers(compute: ComputeConf, n_tasks: int) -> int:
    """Local worker processes for ``n_tasks`` tasks: ``compute.n_jobs`` (``-1``: every core), at most ``n_tasks``."""
    from joblib import cpu_count

    n = cpu_count() if compute.n_jobs == -1 else compute.n_jobs
    return max(1, min(n, n_tasks))


def map_tasks(
    compute: ComputeConf,
    fn: Callable[[C, T], R],
    context: C,
    tasks: Sequence[T],
    *,
    on_done: Callable[[], None] | None = None,
    costs: Sequence[float] | None = None,
) -> list[R]:
    """``[fn(context, t) for t in tasks]`` on the configured backend, in task order.

    ``context`` travels with every task to the local workers (keep it small: settings, not
    data) and is stored once in Ray's object store. ``on_done`` is called in this process once
    per finished task. ``costs`` (e.g. steps per drive) hands the dearest tasks out first, so no
    worker is left with a long task at the end; the results keep the task order.
    """
    tasks = list(tasks)
    done = on_done or (lambda: None)
    if not tasks:
        return []
    order = list(range(len(tasks)))
    if costs is not None:
        order.sort(key=lambda i: -float(costs[i]))
    if compute.backend == "ray":
        return _map_ray(compute, fn, context, tasks, order, done)
    n = n_workers(compute, len(tasks))
    if n == 1:
        out = []
        for t in tasks:
            out.append(fn(context, t))
            done()
        return out
    return _map_local(n, fn, context, tasks, order, done)


# ------------------------------------------------------------------------------------------
# one large object for every task
# ------------------------------------------------------------------------------------------
_SHARED: dict[str, Any] = {}  # per process: the shared objects already loaded, by key (the latest few)
_SHARED_KEEP = 2


class Shared(Generic[T]):
    """A handle to an object that every task of a map reads, loaded once per process.

    The local workers get the context anew with every task, and a Ray task deserialises its
    arguments for every call; a large object (a street network) in the context would be sent
    and rebuilt per task, and whatever a library caches on it lost. The handle is small: it
    names a pickle file (local workers) or an object in Ray's object store, which
    :meth:`get` loads on first use in a process and keeps for the tasks after it. Made by
    :func:`shared`.
    """

    def __init__(self, key: str, path: str | None = None, ref: Any = None) -> None:
        self.key, self.path, self.ref = key, path, ref

    def get(self) -> T:
        """The object (the caller's own one in the calling process)."""
        if self.key not in _SHARED:
            if self.ref is not None:
                import ray

                obj = ray.get(self.ref)
            elif self.path is not None:
                import pickle

                with Path(self.path).open("rb") as fh:
                    obj = pickle.load(fh)
            else:
                raise RuntimeError(f"shared object {self.key} is only in the process that made it")
            while len(_SHARED) >= _SHARED_KEEP:
                _SHARED.pop(next(iter(_SHARED)))
            _SHARED[self.key] = obj
        return _SHARED[self.key]  # type: ignore[no-any-return]


@contextmanager
def shared(compute: ComputeConf, obj: T, n_tasks: int) -> Iterator[Shared[T]]:
    """A :class:`Shared` handle to ``obj`` for the ``n_tasks`` tasks of one :func:`map_tasks` call.

    ``compute=ray``: ``obj`` is put in the object store once. Local workers: it is pickled to a
    temporary file once, removed on exit. In one process (``compute.n_jobs=1`` or a single
    task): nothing is copied, the tasks get ``obj`` itself.
    """
    import uuid

    key = uuid.uuid4().hex
    _SHARED[key] = obj
    path: str | None = None
    try:
        if compute.backend == "ray":
            import ray

            ray_connect(compute.address)
            yield Shared(key, ref=ray.put(obj))
            return
        if n_workers(compute, n_tasks) > 1:
            import pickle

            fd, path = tempfile.mkstemp(prefix="mcan-shared-", suffix=".pickle")
            with os.fdopen(fd, "wb") as fh:
                pickle.dump(obj, fh, protocol=pickle.HIGHEST_PROTOCOL)
        yield Shared(key, path=path)
    finally:
        _SHARED.pop(key, None)
        if path is not None:
            Path(path).unlink(missing_ok=True)


# ------------------------------------------------------------------------------------------
# local worker processes
# ------------------------------------------------------------------------------------------
#: How long a stopped map waits for the tasks in progress to finish their files (s); then the
#: workers are killed and their files are left for ``python -m pipeline.logs repair``.
STOP_GRACE_S = 60.0
_IDLE_WORKER_S = 300.0  # an idle worker process stays this long for the next map (a GA's next generation)


class _Stopped:
    """What a task returns in place of its result when a stop signal reached its worker."""


#: In a worker process: [stop signal received, a task is running].
_WORKER = {"stop": False, "busy": False}


def _worker_init(parent: int) -> None:
    """In a new worker process: watch the parent, and turn SIGINT/SIGTERM into a clean stop.

    The first stop signal ends the task in progress with :class:`~pipeline.errors.Interrupted`
    (so its files are finished, as in a single process) and makes every later task return at
    once; signals while idle, and repeated ones, only mark the stop.
    """
    _watch_parent(parent)
    signal.signal(signal.SIGINT, _on_worker_signal)
    signal.signal(signal.SIGTERM, _on_worker_signal)


def _on_worker_signal(signum: int, frame: FrameType | None) -> None:
    first = not _WORKER["stop"]
    if first and _WORKER["busy"] and deferred_in_callback(signum, frame):
        return  # no exception can leave the compiler's callback: the signal comes again
    _WORKER["stop"] = True
    if first and _WORKER["busy"]:
        raise stop_exception(signum)


def _indexed(fn: Callable[[C, T], R], context: C, i: int, task: T) -> tuple[int, R | _Stopped]:
    """Run one task in a worker; ``_Stopped`` once a stop signal arrived."""
    if _WORKER["stop"]:
        return i, _Stopped()
    _WORKER["busy"] = True
    try:
        return i, fn(context, task)
    except KeyboardInterrupt:
        if not _WORKER["stop"]:
            raise
        return i, _Stopped()
    finally:
        _WORKER["busy"] = False


_WATCHED: list[int] = []  # the parent this worker process watches (set once per worker)


def _watch_parent(parent: int) -> None:
    """In a worker process: end it as soon as the process that handed out its tasks is gone.

    A worker whose parent was killed (``kill -9``) would otherwise run its task to the end and
    keep writing; a daemon thread checks twice a second whether the worker was re-parented.
    The files it was writing are left as they are, for ``python -m pipeline.logs repair``.
    """
    if _WATCHED or os.getpid() == parent:
        return
    _WATCHED.append(parent)

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)  # no clean-up: the parent that would use its results is gone

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


class _StopRequest:
    """The stop signals the calling process received while a map ran (main thread only).

    The first SIGINT or SIGTERM calls ``on_stop`` (which asks the tasks in progress to finish
    their files) and is raised by :meth:`deliver` once they have; a second one, or tasks still
    running :data:`STOP_GRACE_S` later, make :attr:`now` true.
    """

    def __init__(self, on_stop: Callable[[], None]) -> None:
        self.signals: list[int] = []
        self.at = 0.0
        self.on_stop = on_stop
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> _StopRequest:
        if threading.current_thread() is threading.main_thread():
            self._previous = {s: signal.signal(s, self._on_signal) for s in STOP_SIGNALS}
        return self

    def __exit__(self, *exc: object) -> None:
        for s, h in self._previous.items():
            signal.signal(s, h)

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        self.signals.append(signum)
        if len(self.signals) > 1:  # asked twice: stop now, the workers' files are left for repair
            return
        self.at = time.monotonic()
        self.on_stop()
        log.info("stopping: the tasks in progress finish their files (up to %.0f s; press Ctrl-C again to stop "
                 "at once)", STOP_GRACE_S)

    @property
    def now(self) -> bool:
        """Stop at once: asked twice, or the tasks in progress took longer than :data:`STOP_GRACE_S`."""
        return len(self.signals) > 1 or (bool(self.signals) and time.monotonic() - self.at > STOP_GRACE_S)

    def deliver(self) -> None:
        """Raise what the first signal means in this process (its handler before the map)."""
        signum = self.signals[0]
        handler = self._previous.get(signum, signal.default_int_handler)
        if callable(handler):
            handler(signum, None)
        raise KeyboardInterrupt(f"stopped by signal {signal.Signals(signum).name}")


class _StopNow(Exception):
    """A second stop signal: end the map at once."""



def _map_local(n: int, fn: Callable[[C, T], R], context: C, tasks: list[T], order: list[int],
               done: Callable[[], None]) -> list[R]:
    """Run the tasks on ``n`` loky worker processes (reused between maps).

    A SIGINT or SIGTERM of this process is passed on to the workers, whose tasks in progress
    finish their files; once they have returned, the signal is raised here as it would be with
    one process. An exception in one task stops the others the same way before it is raised.
    """
    from joblib.externals.loky import get_reusable_executor

    ex = get_reusable_executor(max_workers=n, timeout=_IDLE_WORKER_S, initializer=_worker_init,
                               initargs=(os.getpid(),))
    results: dict[int, R] = {}
    with _StopRequest(lambda: _signal_workers(ex, signal.SIGTERM)) as stop:
        futures = [ex.submit(_indexed, fn, context, i, tasks[i]) for i in order]
        try:
            error = _collect(futures, results, stop, done)
        except _StopNow:
            _kill_workers(ex)
            raise KeyboardInterrupt("stopped at once; the files being written are left for "
                                    "`python -m pipeline.logs repair`") from None
    if stop.signals or error is not None:
        _shut_down(ex)  # its workers keep the stop mark: the next map starts new ones
    if stop.signals:
        stop.deliver()
    if error is not None:
        raise error
    return [results[i] for i in range(len(tasks))]


def _collect(futures: list[Any], results: dict[int, Any], stop: _StopRequest,
             done: Callable[[], None]) -> BaseException | None:
    """Gather results as tasks finish; on a stop or an error, cancel what has not started and wait
    for the rest. Returns the first task error (``None`` if none)."""
    from concurrent.futures import FIRST_COMPLETED, wait

    error: BaseException | None = None
    pending = set(futures)
    while pending:
        finished, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
        for fut in finished:
            if fut.cancelled():
                continue
            exc = fut.exception()
            if exc is not None:
                if error is None:
                    error = exc
                    stop.on_stop()
                    for other in pending:
                        other.cancel()
                continue
            i, r = fut.result()
            if not isinstance(r, _Stopped):
                results[i] = r
                done()
        if stop.signals:
            for fut in pending:
                fut.cancel()
            if stop.now:
                raise _StopNow
    return error


def _signal_workers(ex: Any, signum: int) -> None:
    """Send ``signum`` to every worker process of the executor ``ex`` (one that already ended is skipped)."""
    for pid in list(getattr(ex, "_processes", {})):
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signum)


def _shut_down(ex: Any, grace_s: float = 10.0) -> None:
    """Shut the executor down; a worker that has not exited ``grace_s`` later is killed (a library's
    exit hook can wait forever for a writer that died, e.g. on a full disk)."""
    import psutil

    procs = []
    for pid in list(getattr(ex, "_processes", {})):
        with contextlib.suppress(psutil.NoSuchProcess):
            procs.append(psutil.Process(pid))
    ex.shutdown(wait=False)
    _, alive = psutil.wait_procs(procs, timeout=grace_s)
    for proc in alive:
        with contextlib.suppress(psutil.NoSuchProcess):
            proc.kill()
    psutil.wait_procs(alive, timeout=grace_s)


def _kill_workers(ex: Any) -> None:
    """Stop every worker of ``ex`` now (SIGKILL) and drop the executor."""
    _signal_workers(ex, signal.SIGKILL)
    with contextlib.suppress(Exception):
        ex.shutdown(wait=False, kill_workers=True)


#: Keeps a Ray node on 127.0.0.1: with it Ray does not swap 127.0.0.1 for the machine's
#: network address, and its GCS, raylet, agents and workers listen on loopback only.
_LOOPBACK_ENV = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
_RAY_ADDRESS: list[str] = []  # the address this process connected Ray to (empty: not connected by us)
_REMOTES: dict[tuple[Any, ...], Any] = {}  # Ray remote functions made by _map_ray


def ray_connect(address: str) -> None:
    """Connect this process to the Ray cluster at ``address`` (once; reconnects when it changes).

    Raises
    ------
    ConfigError
        Ray cannot reach a cluster there (the message names ``compute.address`` and how to start one).
    """
    try:
        import ray
    except ImportError as exc:
        raise ConfigError(f"compute.backend=ray needs Ray, which is not installed here; {_INSTALL}") from exc
    if ray.is_initialized():
        if not _RAY_ADDRESS or _RAY_ADDRESS[0] == address:
            return
        ray.shutdown()
        _RAY_ADDRESS.clear()
        _REMOTES.clear()
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    _check_reachable(address)
    if address == "local" or _loopback(address):
        _stay_on_loopback()
    keep = signal.getsignal(signal.SIGTERM) if threading.current_thread() is threading.main_thread() else None
    try:
        ray.init(address=None if address == "local" else address, include_dashboard=False,
                 logging_level=logging.WARNING, log_to_driver=True,
                 **({"num_cpus": n_workers(ComputeConf(), 1 << 30)} if address == "local" else {}))
    except ConnectionError as exc:
        raise ConfigError(
            f"compute.address={address!r}: no Ray cluster reachable ({exc}). Start one with "
            "`ray start --head` (or pass compute.address=local for a private one on this machine)"
        ) from exc
    finally:
        if keep is not None:  # ray.init replaces the SIGTERM handler with one that exits with code 15
            signal.signal(signal.SIGTERM, keep)
    _RAY_ADDRESS[:] = [address]


def _check_reachable(address: str, timeout_s: float = 5.0, key: str = "compute.address") -> None:
    """A ``host:port`` (or ``ray://host:port``) address answers, and answers as a Ray service does.

    Ray itself retries for minutes against an address where nothing, or a service other than
    Ray, listens; this check takes at most about ``2 * timeout_s``: a TCP connection, then a
    gRPC channel (Ray's GCS and its client server both speak gRPC).
    """
    if address in ("auto", "local"):
        return
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        raise ConfigError(f"{key}={address!r}: give auto, local, host:port or ray://host:port")
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as exc:
        raise ConfigError(f"{key}={address!r}: nothing answers there ({exc}); start the cluster with "
                          "`ray start --head --port=<port>` on that host, or give its address") from exc
    import grpc

    channel = grpc.insecure_channel(f"{host}:{port}")
    try:
        grpc.channel_ready_future(channel).result(timeout=timeout_s)
    except grpc.FutureTimeoutError:
        raise ConfigError(f"{key}={address!r}: a service answers there, but not as Ray does (no gRPC "
                          f"answer in {timeout_s:.0f} s); give the address `ray start --head` printed") from None
    finally:
        channel.close()


def _loopback(address: str) -> bool:
    host = address.removeprefix("ray://").rpartition(":")[0]
    return host in ("127.0.0.1", "localhost", "::1", "[::1]")


def _stay_on_loopback() -> None:
    """Keep this driver (and a private Ray instance) on 127.0.0.1 for a cluster on this machine's
    loopback; Ray reads the setting when imported, so an imported Ray is told too."""
    os.environ.update(_LOOPBACK_ENV)
    from ray._private import ray_constants

    ray_constants.ENABLE_RAY_CLUSTER = False


def check_compute_reachable(cfg: Config) -> None:
    """``compute=ray``: connect to the cluster before any stage works, when a stage will use it.

    Raises
    ------
    ConfigError
        The address answers with nothing, or with something other than Ray (within seconds).
    """
    if cfg.compute.backend == "ray" and ({"track", "tune"} & set(cfg.stages)
                                         or ("generate" in cfg.stages and "city" in cfg.data.sources)):
        ray_connect(cfg.compute.address)


class LauncherReachable(Callback):
    """Hydra callback: a sweep through the Ray launcher (``+cluster=ray``) checks that its
    ``hydra.launcher.ray.init.address`` answers as Ray does before any job is launched (the
    launcher would otherwise retry for minutes). A problem is one line and exit code 2."""

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        launcher = config.hydra.launcher
        if "RayLauncher" not in str(launcher.get("_target_", "")):
            return
        address = OmegaConf.select(launcher, "ray.init.address")
        if address is None:
            return
        try:
            _check_reachable(str(address), key="hydra.launcher.ray.init.address")
        except ConfigError as exc:
            from pipeline.run import release_stderr

            release_stderr()
            print(f"error: {exc}", file=sys.stderr)
            raise SystemExit(2) from None


def ray_disconnect() -> None:
    """Disconnect this process from Ray if :func:`ray_connect` connected it."""
    if _RAY_ADDRESS:
        import ray

        ray.shutdown()
        _RAY_ADDRESS.clear()
        _REMOTES.clear()


def _map_ray(compute: ComputeConf, fn: Callable[[C, T], R], context: C, tasks: list[T], order: list[int],
             done: Callable[[], None]) -> list[R]:
    """Run the tasks as Ray tasks. A SIGINT or SIGTERM (or a task's error) cancels the tasks, which
    raises ``KeyboardInterrupt`` in those in progress so that they finish their files; once they
    have ended, the signal is raised here (the error re-raised) as with local workers."""
    import ray

    ray_connect(compute.address)
    key = (fn, compute.cpus_per_task, _RAY_ADDRESS[0] if _RAY_ADDRESS else "")
    if key not in _REMOTES:  # exported to the cluster once, not once per call (a GA calls once per generation)
        _REMOTES[key] = ray.remote(num_cpus=compute.cpus_per_task, max_retries=0)(fn)
    remote = _REMOTES[key]
    ctx_ref = ray.put(context)
    position = {remote.remote(ctx_ref, tasks[i]): i for i in order}
    results: dict[int, Any] = {}
    pending = list(position)
    error: BaseException | None = None

    def cancel() -> None:
        for ref in pending:
            ray.cancel(ref)

    with _StopRequest(cancel) as stop:
        while pending:
            ready, pending = ray.wait(pending, num_returns=len(pending), timeout=0.5, fetch_local=False)
            for ref in ready:
                try:
                    results[position[ref]] = ray.get(ref)
                except ray.exceptions.TaskCancelledError:
                    continue
                except Exception as exc:  # a task's own error (RayTaskError), raised once the others end
                    if error is None and not stop.signals:
                        error = exc
                        cancel()
                    continue
                done()
            if stop.now:
                raise KeyboardInterrupt("stopped at once; the files being written are left for "
                                        "`python -m pipeline.logs repair`")
    if stop.signals:
        stop.deliver()
    if error is not None:
        raise error
    return [results[i] for i in range(len(tasks))]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextmanager
def local_ray_cluster(num_cpus: int = 2, *, port: int | None = None, cwd: str | os.PathLike[str] | None = None,
                      timeout_s: float = 180.0) -> Iterator[str]:
    """A one-node Ray cluster on 127.0.0.1 for tests and benchmarks; yields its address (``127.0.0.1:P``).

    Runs ``ray start --head --block`` as a child process (its own port, ``num_cpus`` CPUs, no
    dashboard, no usage statistics, a short temporary folder: Ray's socket paths are limited to
    about 107 characters) and stops it on exit by terminating that child, which takes the Ray
    processes it started down with it.
    """
    port = port or _free_port()
    tmp = tempfile.mkdtemp(prefix="ray", dir="/tmp")
    log_path = Path(tmp) / "ray_start.log"
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0", **_LOOPBACK_ENV}
    cmd = [str(Path(sys.executable).with_name("ray")), "start", "--head", "--block", "--node-ip-address=127.0.0.1",
           f"--port={port}", f"--num-cpus={num_cpus}", "--include-dashboard=false", f"--temp-dir={tmp}",
           "--disable-usage-stats"]
    with log_path.open("w") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env, cwd=cwd)
    try:
        deadline = time.monotonic() + timeout_s
        while "Ray runtime started" not in log_path.read_text():
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"ray start did not come up on 127.0.0.1:{port}:\n{log_path.read_text()[-2000:]}")
            time.sleep(0.5)
        yield f"127.0.0.1:{port}"
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        shutil.rmtree(tmp, ignore_errors=True)
