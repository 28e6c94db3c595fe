"""One executor interface for sweeps: every cell a pure function of a serialisable spec.

A *cell* is ``fn(spec) -> result``: ``fn`` a module-level function named
``"package.module:function"`` (importable on every worker), ``spec`` and
``result`` JSON documents in the project's convention (:mod:`aqm_common.jsonutil`).
:func:`run_cells` runs a list of specs through an :class:`Executor`:

- :class:`LocalExecutor`: local processes, all cores by default (``workers = 1``
  runs the cells in this process, one after the other);
- :class:`DaskExecutor`: the workers of a Dask distributed cluster, given the
  scheduler's address (``aqm compare --scheduler tcp://host:8786``).

Both run the same function on the same spec (:func:`execute_cell`, which also
normalises the result through the JSON convention), so the two give identical
results.  Results are kept in a :class:`CellCache` (one JSON file per cell, in
the output directory, keyed by the function name and the spec): a finished
cell is not recomputed while the code is the same (the key includes a
fingerprint of the project's code, :func:`code_fingerprint`), an interrupted
sweep resumes where it stopped.  A
cell that raises is reported as ``failed`` with the exception and its
traceback (and is not cached, so the next run tries again); a worker that dies
fails its cells the same way.  Nothing is dropped: :func:`run_cells` returns
one :class:`CellOutcome` per spec, in the order of the specs.

The closed-loop cell of ``aqm compare`` (and of ``aqm validate``) is
:func:`aqm_bringup.loop_cells.loop_cell`.
"""

from __future__ import annotations

import functools
import hashlib
import importlib
import os
import sys
import time
import traceback
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence


from aqm_common.jsonutil import dumps, from_json

__all__ = ["CELL_FORMAT", "CellOutcome", "CellCache", "Executor", "LocalExecutor", "DaskExecutor",
           "make_executor", "execute_cell", "run_cells", "cell_key", "code_fingerprint", "print_progress",
           "open_sweep", "say"]

#: bump when the meaning of a cached result changes (invalidates every cache)
CELL_FORMAT = 1


# ---------------------------------------------------------------------------- cells
def _resolve(fn_path: str) -> Callable[[dict], Any]:
    module, sep, name = fn_path.partition(":")
    if not sep or not module or not name:
        raise ValueError(f"cell function {fn_path!r} must look like 'package.module:function'")
    return getattr(importlib.import_module(module), name)


def execute_cell(fn_path: str, spec: dict) -> dict:
    """Run one cell where it lands (a worker or this process); never raises.

    Returns ``{"ok": True, "result": ..., "seconds": wall}`` or ``{"ok": False,
    "error": "Type: message", "traceback": ..., "seconds": wall}``.  The result is
    passed through the JSON convention (NaN -> None, inf kept), exactly as the
    cache stores it, so a fresh and a cached result are equal.
    """
    start = time.perf_counter()
    try:
        result = from_json(dumps(_resolve(fn_path)(spec)))
        return {"ok": True, "result": result, "seconds": time.perf_counter() - start}
    except Exception as exc:  # noqa: BLE001 - a cell's failure is data, reported with the cell
        return {"ok": False, "error": f"{type(exc).__name__}: {exc}",
                "traceback": traceback.format_exc(), "seconds": time.perf_counter() - start}


#: the packages whose code a cell's result depends on, and the modules of aqm_bringup that
#: do not compute results (this runner, the presentation, the ROS tooling), left out so that
#: a change there keeps the cache; bump CELL_FORMAT when execute_cell's result changes
CODE_PACKAGES = ("aqm_common", "aqm_plant", "aqm_pid_controller", "aqm_tuner", "aqm_bringup")
NOT_IN_RESULTS = ("runner.py", "compare_report.py", "loop_figures.py", "tuning_figures.py", "cli.py",
                  "calibrate.py",
                  "cli_design.py", "cli_loop.py", "orchestrate.py", "processes.py", "recorder.py",
                  "stack.py",
                  # the ROS adapters and the push bookkeeping: the cells run the loops in-process
                  "node.py", "push.py", "executor.py", "cdr.py")


@functools.lru_cache(maxsize=1)
def code_fingerprint() -> str:
    """SHA-256 of this project's code (every .py/.cc/.cpp/.h file of its packages) and numpy/scipy versions.

    Part of every cell key: after a change of the code a cell is computed again,
    while documents, tests and the modules of :data:`NOT_IN_RESULTS` can change
    without invalidating a sweep.
    """
    from importlib.metadata import PackageNotFoundError, version

    h = hashlib.sha256()
    for pkg in CODE_PACKAGES:
        try:
            roots = list(importlib.import_module(pkg).__path__)
        except ImportError:
            continue
        for root in roots:
            for path in sorted(Path(root).rglob("*")):
                rel = path.relative_to(root)
                if (path.suffix in (".py", ".cc", ".cpp", ".h") and "test" not in rel.parts
                        and rel.as_posix() not in NOT_IN_RESULTS):
                    h.update(f"{pkg}/{rel.as_posix()}\0".encode())
                    h.update(path.read_bytes())
    for lib in ("numpy", "scipy"):
        try:
            h.update(f"{lib}={version(lib)}\0".encode())
        except PackageNotFoundError:
            pass
    return h.hexdigest()[:16]


def cell_key(fn_path: str, spec: Mapping[str, Any]) -> str:
    """Key of a cell: SHA-256 of the canonical JSON of (format, code fingerprint, function, spec)."""
    text = dumps({"format": CELL_FORMAT, "code": code_fingerprint(), "fn": fn_path, "spec": spec},
                 sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:32]


@dataclass
class CellOutcome:
    """What became of one cell.

    ``status``: ``"done"`` (computed now), ``"cached"`` (read from the cache) or
    ``"failed"`` (``error`` says why, ``traceback`` where); ``seconds``: wall
    time of the computation now [s] (0 when cached); ``compute_seconds``: what
    the computation took when it was made (also for a cached cell);
    ``label``: for progress lines.
    """

    index: int
    key: str
    spec: dict
    status: str
    result: Any = None
    error: str | None = None
    traceback: str | None = None
    seconds: float = 0.0
    label: str = ""
    compute_seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return self.status != "failed"


class CellCache:
    """Finished cells as ``<directory>/<key>.json`` ({"fn", "spec", "result"}), written atomically."""

    def __init__(self, directory: str | os.PathLike) -> None:
        self.directory = Path(directory)

    def path(self, key: str) -> Path:
        return self.directory / f"{key}.json"

    def get(self, key: str) -> dict | None:
        """The cached record ``{"result", "seconds"}``, or None (missing or unreadable: recomputed)."""
        try:
            record = from_json(self.path(key).read_text())
            return {"result": record["result"], "seconds": float(record.get("seconds") or 0.0)}
        except (OSError, ValueError, KeyError, TypeError):
            return None

    def put(self, key: str, fn_path: str, spec: dict, result: Any, seconds: float = 0.0) -> None:
        """Keep a finished cell (``seconds``: the wall time it took to compute)."""
        self.directory.mkdir(parents=True, exist_ok=True)
        tmp = self.path(key).with_suffix(f".tmp{os.getpid()}")
        tmp.write_text(dumps({"fn": fn_path, "spec": spec, "result": result, "seconds": seconds}))
        os.replace(tmp, self.path(key))


# ---------------------------------------------------------------------------- executors
class Executor(ABC):
    """Runs ``execute_cell(fn_path, spec)`` for many specs; yields results as they finish."""

    #: shown in progress lines and reports
    description: str = ""

    @abstractmethod
    def run(self, fn_path: str, specs: Sequence[dict]) -> Iterator[tuple[int, dict]]:
        """Yield ``(i, execute_cell-style dict)`` for every spec, in completion order."""

    def close(self) -> None:
        """Release the workers (pending cells are cancelled)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def default_workers() -> int:
    """The cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


class LocalExecutor(Executor):
    """Local processes (``spawn``: a clean interpreter per worker); ``workers = 1``: in this process."""

    def __init__(self, workers: int | None = None) -> None:
        workers = default_workers() if workers is None else int(workers)
        if workers < 1:
            raise ValueError(f"workers = {workers!r} is out of range: must be >= 1")
        self.workers = workers
        self._pool = None
        self.description = ("the calling process" if workers == 1
                            else f"{workers} local processes")

    def run(self, fn_path: str, specs: Sequence[dict]) -> Iterator[tuple[int, dict]]:
        if self.workers == 1 or len(specs) <= 1:
            for i, spec in enumerate(specs):
                yield i, execute_cell(fn_path, spec)
            return
        import concurrent.futures as cf
        import multiprocessing

        if self._pool is None:
            self._pool = cf.ProcessPoolExecutor(max_workers=min(self.workers, len(specs)),
                                                mp_context=multiprocessing.get_context("spawn"))
        futures = {self._pool.submit(execute_cell, fn_path, spec): i for i, spec in enumerate(specs)}
        for fut in cf.as_completed(futures):
            try:
                out = fut.result()
            except Exception as exc:  # noqa: BLE001 - a dead worker (BrokenProcessPool, ...)
                out = {"ok": False, "error": f"worker failed: {type(exc).__name__}: {exc}",
                       "traceback": None, "seconds": 0.0}
            yield futures[fut], out

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


class DaskExecutor(Executor):
    """The workers of a Dask distributed cluster (``address``: its scheduler, e.g. tcp://host:8786).

    Every worker must have this project installed (the same versions): cells
    are sent by function name and spec.  Raises ValueError when the scheduler
    cannot be reached within ``timeout`` [s].
    """

    def __init__(self, address: str, timeout: float = 10.0) -> None:
        try:
            from distributed import Client
        except ImportError as exc:  # pragma: no cover - pinned in requirements.txt
            raise ValueError("--scheduler needs the 'distributed' package (pip install -r "
                             "requirements.txt)") from exc
        try:
            self.client = Client(address, timeout=timeout, set_as_default=False)
        except Exception as exc:  # noqa: BLE001 - OSError, TimeoutError, a malformed address ...
            raise ValueError(f"cannot reach the Dask scheduler at {address!r}: {exc}") from None
        self.address = address
        self._futures: list = []
        n = len(self.client.scheduler_info().get("workers", {}))
        self.description = f"Dask cluster at {address} ({n} workers)"

    def run(self, fn_path: str, specs: Sequence[dict]) -> Iterator[tuple[int, dict]]:
        from distributed import as_completed

        futures = {self.client.submit(execute_cell, fn_path, spec, pure=False): i
                   for i, spec in enumerate(specs)}
        self._futures = list(futures)
        for fut in as_completed(list(futures), loop=self.client.loop):
            try:
                out = fut.result()
            except Exception as exc:  # noqa: BLE001 - KilledWorker, lost connection, ...
                out = {"ok": False, "error": f"worker failed: {type(exc).__name__}: {exc}",
                       "traceback": None, "seconds": 0.0}
            yield futures[fut], out
        self._futures = []

    def close(self) -> None:
        if self._futures:
            self.client.cancel(self._futures)
            self._futures = []
        self.client.close()


def make_executor(workers: int | None = None, scheduler: str | None = None) -> Executor:
    """The executor of the command-line flags: ``--scheduler ADDRESS`` or ``--workers N``."""
    if scheduler:
        return DaskExecutor(scheduler)
    return LocalExecutor(workers)


def say(text: str) -> None:
    """A progress or status line of a sweep command, on stderr (stdout holds the results)."""
    print(text, file=sys.stderr, flush=True)


def open_sweep(args, resolve: Callable[[Any], tuple]) -> tuple[tuple, Executor] | None:
    """A sweep command's flags resolved (``resolve(args)``) and its executor made
    (``--workers``/``--scheduler``); None after the one-line error for a refused flag
    (the command then exits with status 2, before any cell runs)."""
    from aqm_common.params import ParameterError

    try:
        return resolve(args), make_executor(args.workers, args.scheduler)
    except (ParameterError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return None


def print_progress(outcome: CellOutcome, done: int, total: int) -> None:
    """One line per finished cell on stderr: count, status, wall time, label (and the error)."""
    width = len(str(total))
    text = {"done": f"{outcome.seconds:6.2f} s", "cached": "cached  ", "failed": "FAILED  "}[outcome.status]
    line = f"[{done:>{width}}/{total}] {text} {outcome.label}"
    if outcome.error:
        line += f": {outcome.error}"
    print(line, file=sys.stderr, flush=True)


def run_cells(fn_path: str, specs: Sequence[dict], *, executor: Executor | None = None,
              cache: CellCache | None = None, labels: Sequence[str] | None = None,
              progress: Callable[[CellOutcome, int, int], None] | None = None,
              fresh: bool = False) -> list[CellOutcome]:
    """Run every cell (cached ones are read, not recomputed); one outcome per spec, in order.

    Parameters
    ----------
    fn_path : str
        The cell function, ``"package.module:function"``.
    specs : sequence of dict
        JSON-ready specs; equal specs are computed once.
    executor : Executor, optional
        Default: :class:`LocalExecutor` on all cores.
    cache : CellCache, optional
        Where finished cells are kept; None: nothing is kept.
    labels, progress
        A label per spec and a callback ``progress(outcome, done, total)``
        called as each cell finishes (cached ones first).
    fresh : bool
        Recompute cached cells (and overwrite them).
    """
    _resolve(fn_path)                  # a bad name fails here, not in every worker
    specs = [from_json(dumps(s)) for s in specs]
    labels = list(labels) if labels is not None else [f"cell {i}" for i in range(len(specs))]
    total = len(specs)
    keys = [cell_key(fn_path, s) for s in specs]
    outcomes: list[CellOutcome | None] = [None] * total
    done = 0

    def report(i: int, outcome: CellOutcome) -> None:
        nonlocal done
        outcomes[i] = outcome
        done += 1
        if progress is not None:
            progress(outcome, done, total)

    todo: dict[str, list[int]] = {}
    for i, key in enumerate(keys):
        cached = None if (cache is None or fresh) else cache.get(key)
        if cached is not None:
            report(i, CellOutcome(i, key, specs[i], "cached", result=cached["result"], label=labels[i],
                                  compute_seconds=cached["seconds"]))
        else:
            todo.setdefault(key, []).append(i)
    if todo:
        order = list(todo)
        own = executor is None
        executor = LocalExecutor() if own else executor
        try:
            for j, out in executor.run(fn_path, [specs[todo[k][0]] for k in order]):
                key = order[j]
                if out["ok"] and cache is not None:
                    cache.put(key, fn_path, specs[todo[key][0]], out["result"], out["seconds"])
                for i in todo[key]:
                    report(i, CellOutcome(i, key, specs[i], "done" if out["ok"] else "failed",
                                          result=out.get("result"), error=out.get("error"),
                                          traceback=out.get("traceback"), seconds=out["seconds"],
                                          label=labels[i], compute_seconds=out["seconds"]))
        finally:
            if own:
                executor.close()
    missing = [i for i, o in enumerate(outcomes) if o is None]
    for i in missing:               # an executor that lost cells: reported, never dropped
        report(i, CellOutcome(i, keys[i], specs[i], "failed", error="the executor returned no result",
                              label=labels[i]))
    return outcomes  # type: ignore[return-value]
