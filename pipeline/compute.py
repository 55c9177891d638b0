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

import importlib.util
import logging
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

from mcan.errors import ConfigError
from pipeline.schema import ComputeConf, Config

__all__ = [
    "BACKENDS",
    "LAUNCHERS",
    "check_compute",
    "check_launcher",
    "local_ray_cluster",
    "map_tasks",
    "n_workers",
    "ray_connect",
    "ray_disconnect",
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


def _indexed(fn: Callable[[C, T], R], context: C, i: int, task: T, parent: int | None = None) -> tuple[int, R]:
    if parent is not None:
        _watch_parent(parent)
    return i, fn(context, task)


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


def _map_local(n: int, fn: Callable[[C, T], R], context: C, tasks: list[T], order: list[int],
               done: Callable[[], None]) -> list[R]:
    from joblib import Parallel, delayed

    results: dict[int, R] = {}
    par = Parallel(n_jobs=n, backend="loky", return_as="generator_unordered", batch_size=1)
    me = os.getpid()
    gen: Iterator[tuple[int, R]] = par(delayed(_indexed)(fn, context, i, tasks[i], me) for i in order)
    for i, r in gen:
        results[i] = r
        done()
    return [results[i] for i in range(len(tasks))]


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
    try:
        ray.init(address=None if address == "local" else address, include_dashboard=False,
                 logging_level=logging.WARNING, log_to_driver=True,
                 **({"num_cpus": n_workers(ComputeConf(), 1 << 30)} if address == "local" else {}))
    except ConnectionError as exc:
        raise ConfigError(
            f"compute.address={address!r}: no Ray cluster reachable ({exc}). Start one with "
            "`ray start --head` (or pass compute.address=local for a private one on this machine)"
        ) from exc
    _RAY_ADDRESS[:] = [address]


def _check_reachable(address: str, timeout_s: float = 5.0) -> None:
    """A ``host:port`` (or ``ray://host:port``) address answers on TCP; Ray itself retries for minutes."""
    if address in ("auto", "local"):
        return
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        raise ConfigError(f"compute.address={address!r}: give auto, local, host:port or ray://host:port")
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as exc:
        raise ConfigError(f"compute.address={address!r}: nothing answers there ({exc}); start the cluster with "
                          "`ray start --head --port=<port>` on that host, or give its address") from exc


def ray_disconnect() -> None:
    """Disconnect this process from Ray if :func:`ray_connect` connected it."""
    if _RAY_ADDRESS:
        import ray

        ray.shutdown()
        _RAY_ADDRESS.clear()
        _REMOTES.clear()


def _map_ray(compute: ComputeConf, fn: Callable[[C, T], R], context: C, tasks: list[T], order: list[int],
             done: Callable[[], None]) -> list[R]:
    import ray

    ray_connect(compute.address)
    key = (fn, compute.cpus_per_task, _RAY_ADDRESS[0] if _RAY_ADDRESS else "")
    if key not in _REMOTES:  # exported to the cluster once, not once per call (a GA calls once per generation)
        _REMOTES[key] = ray.remote(num_cpus=compute.cpus_per_task, max_retries=0)(fn)
    remote = _REMOTES[key]
    ctx_ref = ray.put(context)
    position = {remote.remote(ctx_ref, tasks[i]): i for i in order}
    refs = list(position)
    results: dict[int, Any] = {}
    pending = list(refs)
    while pending:
        ready, pending = ray.wait(pending, num_returns=1)
        for ref in ready:
            results[position[ref]] = ray.get(ref)
            done()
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
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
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
