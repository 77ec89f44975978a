"""Where per-flight work runs: in the driver process (``local``) or as Ray tasks (``ray``).

The run contract does not change with the executor (docs/ARCHITECTURE.md, "Executors"):

* the driver is the only writer of every stage folder and predictions log. A Ray task
  works in a scratch folder of its own (a copy of what its flight's output held, so a
  registration's link log or a half-built set of cost maps is resumed, not redone) and
  returns the files it wrote; the driver puts them in place atomically, flight by flight,
  as the tasks finish. A killed driver therefore loses at most the flights in flight and
  resumes like a local run;
* stage keys never see the executor (``executor`` is not hashed), so a run started
  locally can be finished on a cluster and is then "up to date";
* a worker that dies mid-task is retried by Ray (``max_retries``); a task's exception comes
  back as the toolkit's one-line error with its flight (``flight D2: ...``), not as a Ray
  traceback.

Ray is an optional extra (``pip install 'udav-toolkit[ray]'``) and is imported only here,
only when ``executor.kind`` is ``ray``. Written on Ray's public task API (``ray.remote``,
``ray.wait``) rather than a scheduler of our own; the scratch-folder hand-over is ours,
because Ray moves objects, not folders.
"""

from __future__ import annotations

import copy
import os
import socket
import tempfile
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from scenes.errors import ConfigError, ToolkitError
from scenes.io import atomic_write_bytes

SCRATCH_PREFIX = "udav-task-"
"""Name prefix of a task's scratch folder (tests check that no such path leaks into outputs)."""


@dataclass(frozen=True)
class ExecutorConfig:
    """``executor``: where the per-flight stages run (not part of any stage key).

    Attributes:
        kind: ``local`` (default: the driver process, no Ray needed) or ``ray``.
        address: the Ray cluster (``ray`` only): ``null`` starts a private local instance,
            ``auto`` joins the cluster ``ray start`` began on this machine, ``HOST:PORT``
            a head node's GCS port (6379 by default) and ``ray://HOST:10001`` a Ray Client
            server.
        num_cpus: CPUs of the private local instance (``address: null``); default all.
        task_cpus: CPUs each per-flight task requests.
        task_gpus: GPUs each segmentation-inference task requests (0: CPU).
        train_gpus: GPUs the segmentation training job requests (default: 1 when the cluster
            has a GPU, else 0). With 0 it trains in the driver, on its CPUs, as a local run does.
        max_retries: times Ray reruns a task whose worker died.
        vlm_actors: size of the VLM actor pool, one model each (``openai``: default one
            actor per base URL).
        vlm_actor_gpus: GPUs each VLM actor requests (default: 1 with the transformers
            backend on a CUDA device, else 0).
    """

    kind: Literal["local", "ray"] = "local"
    address: str | None = None
    num_cpus: int | None = None
    task_cpus: float = 1.0
    task_gpus: float = 0.0
    train_gpus: float | None = None
    max_retries: int = 3
    vlm_actors: int | None = None
    vlm_actor_gpus: float | None = None

    def __post_init__(self) -> None:
        if self.kind not in ("local", "ray"):
            raise ConfigError(f"unknown executor {self.kind!r}.", key="executor.kind",
                              fix="use local (one machine) or ray")
        for name in ("task_cpus", "task_gpus", "train_gpus"):
            if (getattr(self, name) or 0) < 0:
                raise ConfigError(f"{name} must be >= 0, got {getattr(self, name)}.", key=f"executor.{name}")
        if self.num_cpus is not None and self.num_cpus < 1:
            raise ConfigError(f"num_cpus must be >= 1, got {self.num_cpus}.", key="executor.num_cpus")
        if self.vlm_actors is not None and self.vlm_actors < 1:
            raise ConfigError(f"vlm_actors must be >= 1, got {self.vlm_actors}.", key="executor.vlm_actors")
        if self.max_retries < 0:
            raise ConfigError(f"max_retries must be >= 0, got {self.max_retries}.", key="executor.max_retries")


# ----------------------------------------------------------------------------- errors
def _prefixed(err: BaseException, label: str) -> BaseException:
    """``err`` with ``label: `` in front of its message (same type, so the stage marker and the
    CLI line read as in a local run)."""
    out = copy.copy(err)
    if err.args and isinstance(err.args[0], str):
        out.args = (f"{label}: {err.args[0]}", *err.args[1:])
    else:
        out.args = (f"{label}: {err}",)
    return out


class TaskError(ToolkitError, RuntimeError):
    """A remote task failed in a way that is not one of the toolkit's errors (its type and
    message are kept; Ray's own traceback goes to the Ray worker logs)."""


# ----------------------------------------------------------------------------- folders
def snapshot(folder: Path, keep: Callable[[str], bool] = lambda rel: True) -> dict[str, bytes]:
    """relative path -> bytes of every file under ``folder`` that ``keep`` accepts."""
    if not folder.is_dir():
        return {}
    out = {}
    for p in sorted(folder.rglob("*")):
        rel = p.relative_to(folder).as_posix()
        if p.is_file() and not (p.name.startswith(".") and p.name.endswith(".lock")) and keep(rel):
            out[rel] = p.read_bytes()
    return out


def apply_files(folder: Path, written: dict[str, bytes], removed: Sequence[str]) -> None:
    """Put a task's files in place (each written atomically) and delete what it deleted."""
    for rel, data in written.items():
        dest = folder / rel
        dest.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(dest, data)
    for rel in removed:
        (folder / rel).unlink(missing_ok=True)


FolderFn = Callable[[Any, Path, bool], Any]
"""``fn(item, out_dir, progress) -> summary``: per-flight work that writes only under ``out_dir``."""


def _in_scratch(fn: FolderFn, item: Any, before: dict[str, bytes], threads: int | None = None
                ) -> tuple[Any, dict[str, bytes], list[str]]:
    """Run ``fn`` on a worker in a scratch copy of its output folder; (summary, files written or
    changed, files removed)."""
    _limit_threads(threads)
    with tempfile.TemporaryDirectory(prefix=SCRATCH_PREFIX) as tmp:
        root = Path(tmp) / "out"
        apply_files(root, before, ())
        summary = fn(item, root, False)
        after = snapshot(root)
    written = {k: v for k, v in after.items() if before.get(k) != v}
    return summary, written, [k for k in before if k not in after]


# ----------------------------------------------------------------------------- executors
class LocalExecutor:
    """Everything in the driver process, one flight after another (the default)."""

    kind = "local"
    gpus = 0  # the driver's own GPU is used by the work itself (torch), not requested
    node_cpus = float(os.cpu_count() or 1)

    def __init__(self, config: ExecutorConfig | None = None) -> None:
        self.config = config or ExecutorConfig()

    def map(self, fn: Callable[[Any], Any], items: Sequence[Any], *, labels: Sequence[str],
            desc: str = "", cpus: float | None = None, gpus: float | None = None) -> Iterator[tuple[int, Any]]:
        """(index, fn(item)) for each item, in order."""
        for i, item in enumerate(items):
            yield i, fn(item)

    def map_folders(self, fn: FolderFn, items: Sequence[Any], folders: Sequence[Path], *,
                    labels: Sequence[str], desc: str = "", keep: Sequence[Callable[[str], bool]] | None = None,
                    cpus: float | None = None, gpus: float | None = None) -> list[Any]:
        """fn(item, folder, progress=True) for each item, in order; the summaries."""
        return [fn(item, folder, True) for item, folder in zip(items, folders, strict=True)]

    def close(self) -> None:
        pass


class RayExecutor:
    """Per-flight tasks on a Ray cluster; see the module docstring for what the driver keeps."""

    kind = "ray"

    def __init__(self, config: ExecutorConfig) -> None:
        self.config = config
        self.ray = _connect(config)
        self.gpus = float(self.ray.cluster_resources().get("GPU", 0))
        nodes = [n.get("Resources", {}).get("CPU", 0) for n in self.ray.nodes() if n.get("Alive")]
        self.node_cpus = float(max(nodes, default=1) or 1)
        """CPUs of the largest node (the most a task can ask for and still be placed)."""

    def _threads(self, cpus: float | None) -> int:
        """OpenCV threads of a task: its CPUs (Ray pins OpenMP's; OpenCV's own pool would
        otherwise take every core of the node, whatever the task asked for)."""
        return max(1, int(self.config.task_cpus if cpus is None else cpus))

    def _remote(self, fn: Callable[..., Any], cpus: float | None, gpus: float | None, name: str) -> Any:
        c = self.config
        return self.ray.remote(fn).options(num_cpus=c.task_cpus if cpus is None else cpus,
                                           num_gpus=0 if gpus is None else gpus,
                                           max_retries=c.max_retries, name=name)

    def _gather(self, refs: list[Any], labels: Sequence[str], desc: str) -> Iterator[tuple[int, Any]]:
        """(index, result) as tasks finish, with one progress bar over all of them."""
        from ray.exceptions import RayTaskError
        from tqdm import tqdm

        index = {r: i for i, r in enumerate(refs)}
        pending = list(refs)
        try:
            with tqdm(total=len(refs), desc=desc or "tasks", unit="task") as bar:
                while pending:
                    ready, pending = self.ray.wait(pending, num_returns=1)
                    i = index[ready[0]]
                    try:
                        out = self.ray.get(ready[0])
                    except RayTaskError as err:
                        raise task_error(err, labels[i]) from None
                    except self.ray.exceptions.RayError as err:  # worker lost for good, out of retries
                        raise TaskError(f"{labels[i]}: {type(err).__name__}: {str(err).splitlines()[0]}") from None
                    bar.update(1)
                    yield i, out
        finally:
            for r in pending:  # an error stops the stage: do not leave its other tasks running
                self.ray.cancel(r, force=True)

    def map(self, fn: Callable[[Any], Any], items: Sequence[Any], *, labels: Sequence[str],
            desc: str = "", cpus: float | None = None, gpus: float | None = None) -> Iterator[tuple[int, Any]]:
        """(index, fn(item)) as the tasks finish (``fn`` is shipped once)."""
        fn_ref = self.ray.put(fn)
        n = self._threads(cpus)
        refs = [self._remote(_call, cpus, gpus, f"{desc}:{labels[i]}").remote(fn_ref, item, n)
                for i, item in enumerate(items)]
        yield from self._gather(refs, labels, desc)

    def map_folders(self, fn: FolderFn, items: Sequence[Any], folders: Sequence[Path], *,
                    labels: Sequence[str], desc: str = "", keep: Sequence[Callable[[str], bool]] | None = None,
                    cpus: float | None = None, gpus: float | None = None) -> list[Any]:
        """Each item's work in a scratch copy of its folder on a worker; the driver writes the
        returned files into the folder as each task finishes. The summaries, in item order."""
        fn_ref = self.ray.put(fn)
        refs = []
        for i, (item, folder) in enumerate(zip(items, folders, strict=True)):
            before = snapshot(folder, keep[i] if keep is not None else (lambda rel: True))
            refs.append(self._remote(_in_scratch, cpus, gpus, f"{desc}:{labels[i]}").remote(
                fn_ref, item, before, self._threads(cpus)))
        out: list[Any] = [None] * len(refs)
        for i, (summary, written, removed) in self._gather(refs, labels, desc):
            apply_files(folders[i], written, removed)
            out[i] = summary
        return out

    def plan_on_pool(self, remote: Any, queries: Sequence[Any], log: Any, *, desc: str = "") -> Any:
        """Fill the predictions ``log`` with ``remote``'s planner (a
        :class:`pipeline.planners.registry.RemotePlanner`) on a pool of actors, one model each.

        Query batches go to idle actors only (back-pressure: one batch in flight per actor, so a
        slow model is never flooded and a fast one never starves). Each batch's records and new
        cache answers come back here; this process appends both. An actor that dies is
        restarted by Ray (its model loaded again) and its batch retried. Hand-written rather
        than ``ray.util.ActorPool`` because a failed batch must be named in the error line.
        """
        from ray.exceptions import RayError, RayTaskError
        from tqdm import tqdm

        from planning.log import LogFill
        from vlm.cache import ResponseCache

        c = self.config
        cache = ResponseCache(remote.cache) if remote.cache is not None else None
        entries = self.ray.put(cache.entries() if cache is not None else None)
        gpus = c.vlm_actor_gpus if c.vlm_actor_gpus is not None else (remote.gpus if self.gpus > 0 else 0.0)
        actor_cls = self.ray.remote(PlannerActor).options(
            num_cpus=c.task_cpus, num_gpus=gpus, max_restarts=c.max_retries, max_task_retries=c.max_retries)
        actors = [actor_cls.remote(remote.build, i, entries) for i in range(max(1, c.vlm_actors or remote.actors))]

        def get(ref: Any, label: str) -> Any:
            try:
                return self.ray.get(ref)
            except RayTaskError as err:
                raise task_error(err, label) from None
            except RayError as err:
                raise TaskError(f"{label}: {type(err).__name__}: {str(err).splitlines()[0]}") from None

        try:
            name, batch_size, expected = get(actors[0].face.remote(list(queries)), f"{desc} model")
            if remote.describe is not None and remote.record is not None:
                remote.record(get(actors[0].describe.remote(remote.describe), f"{desc} model"))
            fill = LogFill(_Face(name, batch_size), queries, log, drop_unlisted=True, expected=expected)
            chunks = fill.chunks()
            labels = [f"flight {ch[0].flight} frame {ch[0].frame_id}" for ch in chunks]
            idle, nxt = list(actors), 0
            inflight: dict[Any, tuple[Any, int]] = {}
            with tqdm(total=len(chunks), desc=desc or "plan", unit="batch") as bar:
                while nxt < len(chunks) or inflight:
                    while idle and nxt < len(chunks):
                        actor = idle.pop()
                        inflight[actor.plan.remote(nxt, chunks[nxt])] = (actor, nxt)
                        nxt += 1
                    ready, _ = self.ray.wait(list(inflight), num_returns=1)
                    actor, i = inflight.pop(ready[0])
                    _, records, fresh = get(ready[0], labels[i])
                    for e in fresh:
                        if cache is not None:
                            cache.put(e.key, e.texts, e.latency_s, e.tokens, e.meta)
                    fill.accept(records)
                    idle.append(actor)
                    bar.update(1)
            return fill.finish()
        finally:
            for a in actors:
                self.ray.kill(a)

    def close(self) -> None:
        pass  # the cluster outlives the run; a private local instance ends with the driver process


@dataclass
class _Face:
    """What the driver's :class:`planning.log.LogFill` needs of a planner held by actors."""

    name: str
    batch_size: int | None

    def expected(self, queries: Sequence[Any]) -> dict[Any, str]:  # pragma: no cover - given to LogFill
        raise RuntimeError("the expected records come from the actor")

    def plan_batch(self, queries: Sequence[Any]) -> list[Any]:  # pragma: no cover - planned on actors
        raise RuntimeError("planned on the actors")


class PlannerActor:
    """A Ray actor holding one planner (one model) with a detached copy of the response cache."""

    def __init__(self, build: Callable[[int, Any], Any], index: int, entries: list[Any] | None) -> None:
        from vlm.cache import ResponseCache

        self.cache = ResponseCache.detached(entries) if entries is not None else None
        self.planner = build(index, self.cache)

    def face(self, queries: list[Any]) -> tuple[str, int | None, dict[Any, str]]:
        return self.planner.name, self.planner.batch_size, self.planner.expected(queries)

    def describe(self, fn: Callable[[Any], dict[str, Any]]) -> dict[str, Any]:
        return fn(self.planner)

    def plan(self, i: int, chunk: list[Any]) -> tuple[int, list[Any], list[Any]]:
        records = self.planner.plan_batch(chunk)
        return i, records, self.cache.take_fresh() if self.cache is not None else []


def _limit_threads(n: int | None) -> None:
    if n is not None:
        import cv2

        cv2.setNumThreads(n)


def _call(fn: Callable[[Any], Any], item: Any, threads: int | None = None) -> Any:
    _limit_threads(threads)
    return fn(item)


def task_error(err: Any, label: str) -> BaseException:
    """The exception a failed task raised, labelled with its flight (or query batch)."""
    cause = getattr(err, "cause", None)
    if isinstance(cause, ToolkitError):
        return _prefixed(cause, label)
    if isinstance(cause, BaseException):
        return TaskError(f"{label}: {type(cause).__name__}: {cause} (the worker's traceback is in "
                         "the Ray logs, /tmp/ray/session_latest/logs)")
    return TaskError(f"{label}: {str(err).splitlines()[0] if str(err) else type(err).__name__}")


# ----------------------------------------------------------------------------- connecting
def _host_port(address: str) -> tuple[str, int] | None:
    addr = address.removeprefix("ray://")
    host, sep, port = addr.rpartition(":")
    if not sep or not port.isdigit():
        return None
    return host.strip("[]"), int(port)


_H2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + bytes([0, 0, 0, 4, 0, 0, 0, 0, 0])
"""The HTTP/2 client preface and an empty SETTINGS frame: a gRPC server (Ray's GCS, the Ray
Client server) answers with a SETTINGS frame of its own."""


def _probe(host_port: tuple[str, int], timeout: float) -> str | None:
    """Why ``host_port`` is not a Ray head (None: it speaks gRPC). ``ray.init`` itself waits
    for minutes on a port that accepts and stays silent."""
    try:
        with socket.create_connection(host_port, timeout=timeout) as sock:
            sock.settimeout(timeout)
            sock.sendall(_H2_PREFACE)
            head = sock.recv(9)
    except TimeoutError:
        return f"no answer within {timeout:g} s"
    except OSError as err:
        return (err.strerror or type(err).__name__).lower()
    if len(head) < 9 or head[3] != 4:
        return "the port is open but does not speak Ray's gRPC"
    return None


def _connect(config: ExecutorConfig) -> Any:
    """``ray.init`` for ``config``, with one clear line for a missing extra or a cluster that
    does not answer (checked with a plain TCP connect first: ``ray.init`` would otherwise
    retry for a minute and print its own traceback)."""
    try:
        import ray
    except ImportError:
        raise ConfigError("executor 'ray' needs Ray, which is not installed.", key="executor.kind",
                          fix="pip install 'udav-toolkit[ray]', or use executor: local") from None
    if ray.is_initialized():
        return ray
    address = config.address
    start = ("ray start --head --port 6379 on the head node (and ray start --address HEAD:6379 on "
             "each worker), or use executor: local")
    if address not in (None, "", "local", "auto"):
        hp = _host_port(address)
        if hp is None:
            raise ConfigError(f"executor.address {address!r} is not HOST:PORT or ray://HOST:PORT.",
                              key="executor.address", fix="e.g. address: 10.0.0.5:6379")
        why = _probe(hp, float(os.environ.get("UDAV_RAY_CONNECT_TIMEOUT", "5")))
        if why is not None:
            raise ConfigError(f"no Ray cluster answers at {address} ({why}).", key="executor.address",
                              fix=start)
    kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False,
                              "logging_level": "ERROR", "configure_logging": True}
    with _quiet_stderr() as said:
        try:
            if address in (None, "", "local"):
                ray.init(num_cpus=config.num_cpus, **kwargs)
            else:
                ray.init(address=address, **kwargs)
        except ConnectionError as err:
            said.drop()
            raise ConfigError(f"no Ray cluster answers at {address} ({str(err).splitlines()[0]}).",
                              key="executor.address", fix=start) from None
    return ray


class _Captured:
    def __init__(self) -> None:
        self.keep = True

    def drop(self) -> None:
        self.keep = False


@contextmanager
def _quiet_stderr() -> Iterator[_Captured]:
    """Hold what Ray's C++ core writes to file descriptor 2 while it connects (a retry line a
    second for a port that is not a Ray head); replayed when the connection works, dropped
    when it fails and the one-line error says why."""
    import sys

    said = _Captured()
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as buf:
        os.dup2(buf.fileno(), 2)
        try:
            yield said
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            if said.keep:
                buf.seek(0)
                sys.stderr.write(buf.read().decode(errors="replace"))


def open_executor(config: ExecutorConfig) -> LocalExecutor | RayExecutor:
    """The executor of ``config`` (connects to Ray for ``kind: ray``)."""
    return RayExecutor(config) if config.kind == "ray" else LocalExecutor(config)


Executor = LocalExecutor | RayExecutor


__all__ = ["SCRATCH_PREFIX", "Executor", "ExecutorConfig", "LocalExecutor", "RayExecutor", "TaskError",
           "apply_files", "open_executor", "snapshot", "task_error"]
