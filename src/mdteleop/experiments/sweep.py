"""Sweep runner: run many independent trials, persist them as they finish, resume.

A *condition* is a flat ``dict`` of JSON scalars (``str``, ``int``, ``float``, ``bool``,
``None``) that fully describes one trial, including its own integer ``seed`` (see
:func:`trial_seed`). A *trial function* ``trial_fn(cfg: dict) -> dict`` runs one trial
and returns a flat ``dict`` of metric scalars (SI units, the names of SPEC §6).

:func:`run_sweep` runs every condition once, on any :class:`concurrent.futures.Executor`
(or serially in-process), and returns one row per condition: the ``trial_id``, the
condition fields and the metric fields.

Guarantees

* **Determinism.** The trial function receives exactly the condition dict, and nothing
  about the run (list position, executor, worker count, batch size) enters it, so the
  consolidated table is identical for serial runs, ``ProcessPoolExecutor(N)`` and a Dask
  ``Client(...).get_executor()``. Rows are sorted by a stable key (:data:`DEFAULT_SORT`
  columns that exist, then ``trial_id``); metric columns follow the condition columns in
  alphabetical order.
* **Persistence.** Each finished batch of trials (one trial by default) is written at once
  to ``out_dir/parts/part-<hash>.parquet`` via a temporary file and :func:`os.replace`,
  so a killed run leaves only complete part files. With ``flush_s > 0`` finished trials
  are collected for up to ``flush_s`` seconds and written together (one part file costs
  ~10 ms: parquet encoding and fsync, more than a short trial); whatever is collected is
  also written when the sweep ends in any way (done, a failing trial, Ctrl-C, an
  exception), so only a hard kill (SIGKILL, power loss) can lose the trials of the last
  ``flush_s`` seconds. At the end all parts belonging to the sweep are consolidated into
  ``out_dir/trials.parquet`` (atomically as well) and compacted into a single part.
* **Resume.** A trial is identified by :func:`trial_id`, a hash of its canonical condition.
  A rerun with the same ``out_dir`` skips every trial already present in ``parts/``.
  Parts of other trials (e.g. of a sweep with more repetitions) are left untouched and
  not included in ``trials.parquet``. One sweep at a time may use an ``out_dir``.

Requirements on the trial function

* It must be a **picklable top-level function** (defined with ``def`` at module level in
  an importable module, not a lambda, closure or bound method of a local object), because
  executors ship it to worker processes by reference; for a Dask cluster the module must
  also be importable on the workers.
* It must be deterministic given ``cfg`` (derive all randomness from ``cfg["seed"]``) and
  return the same metric keys for every trial of an experiment (a key missing in some
  rows becomes NaN/None there).
* Its result keys may repeat condition keys only with equal values.

An exception inside a trial stops the sweep: trials that finished are kept, pending ones
are cancelled, and :class:`TrialError` names the failing condition.
"""

from __future__ import annotations

import concurrent.futures as cf
import hashlib
import io
import json
import math
import os
import pickle
import queue
import time
import traceback
import uuid
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow.parquet as pq

__all__ = [
    "DEFAULT_MAX_PENDING",
    "DEFAULT_SORT",
    "MAX_PENDING",
    "PARTS_DIR",
    "TRIAL_ID",
    "TRIALS_FILE",
    "TrialError",
    "TrialFn",
    "canonical_json",
    "executor_for",
    "finished_trial_ids",
    "read_trials",
    "run_sweep",
    "trial_id",
    "trial_seed",
]

TrialFn = Callable[[dict], dict]

TRIAL_ID = "trial_id"
"""Column holding :func:`trial_id` of each row."""
PARTS_DIR = "parts"
"""Sub-directory of ``out_dir`` that holds the per-batch part files."""
TRIALS_FILE = "trials.parquet"
"""Consolidated result file inside ``out_dir``."""
DEFAULT_SORT: tuple[str, ...] = (
    "experiment",
    "subject",
    "repetition",
    "session",
    "round",
    "delay_s",
    "method",
    "velocity_m_per_s",
    "limit_m",
)
"""Columns (those present) that order the consolidated table; ``trial_id`` breaks ties."""

DEFAULT_MAX_PENDING = 64
"""Default submission window of :func:`run_sweep` (batches in flight): enough to keep a
few dozen workers busy, a few MB of conditions and results in the parent."""
MAX_PENDING = 65_536
"""Upper bound of ``max_pending``."""

_PART_PREFIX = "part-"
_PART_SUFFIX = ".parquet"
_SIGNIFICANT_DIGITS = 12  # floats equal to 12 significant digits identify the same trial


class TrialError(RuntimeError):
    """A trial (or the worker running it) failed.

    Attributes: ``condition`` (the failing condition dict), ``trial_id`` and ``details``
    (the formatted traceback from the worker, or ``""``).
    """

    def __init__(self, message: str, condition: Mapping[str, Any], tid: str, details: str = ""):
        super().__init__(message)
        self.condition = dict(condition)
        self.trial_id = tid
        self.details = details


# --------------------------------------------------------------------------- identity


def _plain(value: Any, what: str) -> Any:
    """Return ``value`` as a plain Python JSON scalar or raise ValueError naming ``what``."""
    if isinstance(value, np.generic):
        value = value.item()
    if value is None or isinstance(value, (bool, str, int, float)):
        return value
    raise ValueError(
        f"{what} must be a str, int, float, bool or None, got {type(value).__name__} {value!r}"
    )


def _canonical(value: Any, what: str) -> Any:
    """Canonical form used for hashing: nested lists/dicts of canonical scalars.

    Floats are rounded to 12 significant digits (so ``0.35`` and ``0.35000000000000003``,
    e.g. from a unit conversion, identify the same trial) and integral floats become ints
    (``0.0`` and ``0`` are the same value). NaN and infinities are rejected.
    """
    if isinstance(value, Mapping):
        out = {}
        for key, item in value.items():
            if not isinstance(key, str):
                raise ValueError(f"{what} keys must be str, got {key!r}")
            out[key] = _canonical(item, f"{what}[{key!r}]")
        return out
    if isinstance(value, (list, tuple)):
        return [_canonical(item, f"{what}[{i}]") for i, item in enumerate(value)]
    value = _plain(value, what)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"{what} must be finite, got {value!r}")
        value = float(f"{value:.{_SIGNIFICANT_DIGITS}g}")
        if value.is_integer():
            return int(value)
    return value


def canonical_json(value: Any, what: str = "value") -> str:
    """Canonical JSON text of a scalar, list or dict (sorted keys, rounded floats).

    ``what`` names the value in the ValueError raised for non-scalars or NaN/inf.
    """
    return json.dumps(_canonical(value, what), sort_keys=True, separators=(",", ":"))


def _digest_int(value: Any) -> int:
    digest = hashlib.blake2b(canonical_json(value).encode(), digest_size=16).digest()
    return int.from_bytes(digest, "little")


def _check_seed(seed: Any, what: str) -> int:
    if isinstance(seed, np.integer):
        seed = int(seed)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"{what} must be a non-negative int, got {seed!r}")
    return seed


def trial_seed(base_seed: int, *keys: Any) -> int:
    """Seed in ``[0, 2**63)`` derived from ``base_seed`` and identity ``keys``.

    ``keys`` are scalars, lists or dicts (e.g. ``trial_seed(7, "A", "repetition", 3)`` or
    ``trial_seed(7, identity_dict)``); each is hashed from its canonical JSON and fed with
    ``base_seed`` to :class:`numpy.random.SeedSequence`. The seed depends only on these
    values (``5`` and ``"5"`` differ, dict key order does not matter), never on list
    positions, executors or worker counts. It fits an int64 column and
    ``numpy.random.default_rng``.
    """
    base = _check_seed(base_seed, "base_seed")
    seq = np.random.SeedSequence([base, *(_digest_int(key) for key in keys)])
    hi, lo = (int(word) for word in seq.generate_state(2, dtype=np.uint32))
    return ((hi << 32) | lo) >> 1


def trial_id(condition: Mapping[str, Any]) -> str:
    """Stable id of a condition: 20 hex digits of the hash of its canonical JSON."""
    if not isinstance(condition, Mapping):
        raise ValueError(f"a condition must be a dict, got {type(condition).__name__}")
    text = canonical_json(dict(condition), "condition")
    return hashlib.blake2b(text.encode(), digest_size=10).hexdigest()


def _validated_conditions(conditions: Iterable[Mapping[str, Any]]) -> list[tuple[str, dict]]:
    out: list[tuple[str, dict]] = []
    seen: dict[str, int] = {}
    for index, condition in enumerate(conditions):
        if not isinstance(condition, Mapping):
            raise ValueError(
                f"condition {index} must be a dict, got {type(condition).__name__}"
            )
        if TRIAL_ID in condition:
            raise ValueError(f"condition {index} must not contain the reserved key {TRIAL_ID!r}")
        if "seed" not in condition:
            raise ValueError(f"condition {index} has no 'seed': {dict(condition)!r}")
        plain = {}
        for key, value in condition.items():
            if not isinstance(key, str):
                raise ValueError(f"condition {index} has a non-str key {key!r}")
            plain[key] = _plain(value, f"condition {index} field {key!r}")
        _check_seed(plain["seed"], f"condition {index} field 'seed'")
        tid = trial_id(plain)
        if tid in seen:
            raise ValueError(
                f"conditions {seen[tid]} and {index} describe the same trial: {plain!r}"
            )
        seen[tid] = index
        out.append((tid, plain))
    if not out:
        raise ValueError("conditions is empty")
    return out


# --------------------------------------------------------------------------- worker side


def _checked_result(result: Any, condition: Mapping[str, Any]) -> dict:
    if not isinstance(result, Mapping):
        raise ValueError(f"trial_fn must return a dict, got {type(result).__name__}")
    row = {}
    for key, value in result.items():
        if not isinstance(key, str):
            raise ValueError(f"trial result key {key!r} is not a str")
        if key == TRIAL_ID:
            raise ValueError(f"trial result must not contain the reserved key {TRIAL_ID!r}")
        value = _plain(value, f"trial result field {key!r}")
        if key in condition:
            if value != condition[key]:
                raise ValueError(
                    f"trial result field {key!r}={value!r} contradicts the condition's "
                    f"{condition[key]!r}"
                )
            continue
        row[key] = value
    return row


def _run_batch(trial_fn: TrialFn, batch: list[tuple[str, dict]]) -> list[tuple]:
    """Run a batch of trials (in a worker); stop at the first failing trial.

    Returns ``(trial_id, metrics, None, None)`` per finished trial and, for a failure,
    ``(trial_id, None, "Type: message", traceback_text)`` as the last entry.
    """
    outcomes: list[tuple] = []
    for tid, condition in batch:
        try:
            row = _checked_result(trial_fn(dict(condition)), condition)
        except Exception as exc:  # reported to the caller with its condition
            outcomes.append((tid, None, f"{type(exc).__name__}: {exc}", traceback.format_exc()))
            break
        outcomes.append((tid, row, None, None))
    return outcomes


# --------------------------------------------------------------------------- storage


def read_trials(path: str | os.PathLike) -> pd.DataFrame:
    """Read a parquet file written by this module.

    Reads single-threaded: pyarrow's threaded reader intermittently aborts the interpreter
    at exit ("terminate called without an active exception", apache/arrow#34314), and the
    tables here are small.
    """
    return pd.read_parquet(path, use_threads=False)


def _atomic_write_parquet(frame: pd.DataFrame, path: Path) -> None:
    buffer = io.BytesIO()
    frame.to_parquet(buffer, index=False)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    try:
        with open(tmp, "wb") as handle:
            handle.write(buffer.getvalue())
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _part_files(parts: Path) -> list[Path]:
    return sorted(p for p in parts.glob(f"{_PART_PREFIX}*{_PART_SUFFIX}") if p.is_file())


def _done_ids(parts: Path) -> set[str]:
    done: set[str] = set()
    for part in _part_files(parts):
        try:
            table = pq.read_table(part, columns=[TRIAL_ID], use_threads=False)
        except Exception as exc:
            raise ValueError(f"unreadable part file {part.name}: {exc}") from exc
        done.update(table.column(TRIAL_ID).to_pylist())
    return done


def finished_trial_ids(out_dir: str | os.PathLike) -> set[str]:
    """Ids of the trials already stored in ``out_dir/parts`` (empty if there are none)."""
    parts = Path(out_dir) / PARTS_DIR
    return _done_ids(parts) if parts.is_dir() else set()


def _write_part(parts: Path, frame: pd.DataFrame, tag: str = "") -> Path:
    name = hashlib.blake2b("".join(frame[TRIAL_ID]).encode(), digest_size=8).hexdigest()
    path = parts / f"{_PART_PREFIX}{tag}{name}{_PART_SUFFIX}"
    _atomic_write_parquet(frame, path)
    return path


def _persist(parts: Path, outcomes: list[tuple], by_id: Mapping[str, dict]) -> int:
    """Write the finished trials of one batch as a part file; return their number."""
    rows = [
        {TRIAL_ID: tid, **by_id[tid], **metrics}
        for tid, metrics, error, _ in outcomes
        if error is None
    ]
    if rows:
        _write_part(parts, pd.DataFrame.from_records(rows))
    return len(rows)


def _first_failure(outcomes: list[tuple], by_id: Mapping[str, dict]) -> TrialError | None:
    for tid, _, error, details in outcomes:
        if error is not None:
            condition = by_id[tid]
            return TrialError(
                f"trial {tid} failed with {error} for condition {canonical_json(condition)}",
                condition,
                tid,
                details or "",
            )
    return None


def _sorted_frame(frame: pd.DataFrame, condition_keys: list[str], sort_by: Sequence[str]):
    metric_keys = sorted(c for c in frame.columns if c != TRIAL_ID and c not in condition_keys)
    frame = frame[[TRIAL_ID, *condition_keys, *metric_keys]]
    keys = [c for c in sort_by if c in frame.columns and c != TRIAL_ID] + [TRIAL_ID]
    try:
        frame = frame.sort_values(keys, kind="mergesort", na_position="last")
    except TypeError as exc:
        raise ValueError(f"cannot sort trials by {keys} (mixed value types): {exc}") from exc
    return frame.reset_index(drop=True)


def _member(ids: pd.Series, wanted: set[str]) -> np.ndarray:
    """Boolean mask of ``ids`` in ``wanted`` (a hash lookup per row; pandas' ``isin`` on
    Arrow-backed strings is quadratic-ish here)."""
    return np.fromiter((tid in wanted for tid in ids), dtype=bool, count=len(ids))


def _consolidate(out: Path, parts: Path, conds: list[tuple[str, dict]], sort_by) -> pd.DataFrame:
    """Write ``trials.parquet`` from the parts holding this sweep's trials, then compact."""
    wanted = {tid for tid, _ in conds}
    sources: dict[Path, pd.DataFrame] = {}
    masks: dict[Path, np.ndarray] = {}
    for part in _part_files(parts):
        frame = read_trials(part)
        mask = _member(frame[TRIAL_ID], wanted)
        if mask.any():
            sources[part] = frame
            masks[part] = mask
    merged = pd.concat(
        [frame[masks[part]] for part, frame in sources.items()], ignore_index=True
    ).drop_duplicates(TRIAL_ID, keep="first")
    missing = len(wanted) - len(merged)
    if missing:
        raise ValueError(f"{missing} trials are missing from the part files after the sweep")
    condition_keys: list[str] = []
    for _, condition in conds:
        condition_keys.extend(k for k in condition if k not in condition_keys)
    frame = _sorted_frame(merged, condition_keys, sort_by)
    _atomic_write_parquet(frame, out / TRIALS_FILE)
    if len(sources) > 1:
        _compact(parts, sources, frame)
    return read_trials(out / TRIALS_FILE)


def _compact(parts: Path, sources: Mapping[Path, pd.DataFrame], frame: pd.DataFrame) -> None:
    """Replace the sweep's part files by one; rows of other trials move to their own part.

    New parts are written before old ones are removed: a kill in between leaves
    duplicate rows (dropped on reading), never missing ones.
    """
    wanted = set(frame[TRIAL_ID])
    written = {_write_part(parts, frame, tag="c")}
    for other in sources.values():
        other = other[~_member(other[TRIAL_ID], wanted)]
        if len(other):
            written.add(_write_part(parts, other.reset_index(drop=True), tag="o"))
    for part in sources:
        if part not in written:
            part.unlink()


# --------------------------------------------------------------------------- progress


@contextmanager
def _progress_bar(total: int, done: int, enabled: bool) -> Iterator[Callable[[int], None]]:
    if not enabled:  # no bar: rich's import (about 40 ms, before any trial) is not needed
        yield lambda n: None
        return
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    console = Console(stderr=True)
    show = console.is_terminal
    with Progress(
        TextColumn("[bold]trials"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console,
        disable=not show,
    ) as bar:
        task = bar.add_task("trials", total=total, completed=done)
        yield lambda n: bar.advance(task, n)


# --------------------------------------------------------------------------- executors


@contextmanager
def executor_for(
    workers: int | None = None, dask_address: str | None = None
) -> Iterator[cf.Executor | None]:
    """Executor for the CLI's ``--workers N`` / ``--dask ADDRESS`` options (a context).

    Yields ``None`` (serial, in-process) when neither is given or ``workers == 1``, a
    :class:`~concurrent.futures.ProcessPoolExecutor` with ``workers`` processes, or the
    executor of a :class:`dask.distributed.Client` connected to the scheduler at
    ``dask_address`` (e.g. ``"tcp://10.0.0.5:8786"``). Everything is shut down on exit.
    """
    if workers is not None and (
        isinstance(workers, bool) or not isinstance(workers, int) or workers < 1
    ):
        raise ValueError(f"workers must be an int >= 1, got {workers!r}")
    if dask_address is not None and workers is not None:
        raise ValueError(
            f"give either workers ({workers!r}) or dask_address ({dask_address!r}), not both"
        )
    if dask_address is not None:
        if not isinstance(dask_address, str) or not dask_address.strip():
            raise ValueError(f"dask_address must be a scheduler address, got {dask_address!r}")
        from dask.distributed import Client

        with Client(dask_address) as client:
            yield client.get_executor()
    elif workers is None or workers == 1:
        yield None
    else:
        with cf.ProcessPoolExecutor(workers) as pool:
            yield pool


# --------------------------------------------------------------------------- driver


def _batches(todo: list[tuple[str, dict]], batch_size: int) -> Iterator[list[tuple[str, dict]]]:
    # a generator: with the submission window, batches are cut only as they are submitted
    for i in range(0, len(todo), batch_size):
        yield todo[i : i + batch_size]


class _Writer:
    """Collects finished trials and writes them as part files (see ``flush_s``)."""

    def __init__(self, parts: Path, by_id: Mapping[str, dict], flush_s: float, advance):
        self.parts = parts
        self.by_id = by_id
        self.flush_s = flush_s
        self.advance = advance
        self.buffer: list[tuple] = []
        self.since: float | None = None

    def add(self, outcomes: list[tuple]) -> None:
        finished = [outcome for outcome in outcomes if outcome[2] is None]
        if finished:
            self.buffer.extend(finished)
            if self.since is None:
                self.since = time.monotonic()
            self.advance(len(finished))
        if self.due_in() == 0.0:
            self.flush()

    def due_in(self) -> float | None:
        """Seconds until the collected trials must be written (None: nothing collected)."""
        if self.since is None:
            return None
        return max(0.0, self.flush_s - (time.monotonic() - self.since))

    def flush(self) -> None:
        if self.buffer:
            _persist(self.parts, self.buffer, self.by_id)
        self.buffer = []
        self.since = None


def _run_serial(trial_fn, batches, writer: _Writer) -> None:
    try:
        for batch in batches:
            outcomes = _run_batch(trial_fn, batch)
            writer.add(outcomes)
            failure = _first_failure(outcomes, writer.by_id)
            if failure is not None:
                raise failure
    finally:
        writer.flush()


def _run_executor(trial_fn, batches, writer: _Writer, executor, max_pending: int) -> None:
    try:
        pickle.dumps(trial_fn)
    except Exception as exc:
        raise ValueError(
            f"trial_fn {trial_fn!r} must be a picklable top-level function: {exc}"
        ) from exc
    by_id = writer.by_id
    # finished futures arrive on a queue (a done-callback each): one step per completion,
    # where waiting on the set of pending futures costs a pass over all of them every time
    finished: queue.SimpleQueue = queue.SimpleQueue()
    # at most max_pending batches are submitted and not yet collected: the parent holds
    # max_pending futures (with their conditions and, once done, their results) whatever
    # the number of trials, instead of one per batch of the whole sweep
    pending: dict[cf.Future, list[tuple[str, dict]]] = {}

    def submit_next() -> None:
        batch = next(batches, None)
        if batch is not None:
            future = executor.submit(_run_batch, trial_fn, batch)
            pending[future] = batch
            future.add_done_callback(finished.put)

    for _ in range(max_pending):
        submit_next()
    failure: TrialError | None = None
    try:
        while pending:
            try:
                future = finished.get(timeout=writer.due_in())
            except queue.Empty:  # the collected trials are due to be written
                future = None
            # a cancelled future calls back too, after it left ``pending``: it is skipped
            batch = pending.pop(future, None) if future is not None else None
            if batch is not None:
                try:
                    outcomes = future.result()
                except Exception as exc:  # the worker itself failed (crash, pickling, ...)
                    tid, condition = batch[0]
                    failure = failure or TrialError(
                        f"worker failed with {type(exc).__name__}: {exc} while running a "
                        f"batch of {len(batch)} trial(s) starting with trial {tid}, "
                        f"condition {canonical_json(condition)}",
                        condition,
                        tid,
                        "".join(traceback.format_exception(exc)),
                    )
                else:
                    writer.add(outcomes)
                    failure = failure or _first_failure(outcomes, by_id)
                if failure is None:
                    submit_next()
            if writer.due_in() == 0.0:
                writer.flush()
            if failure is not None:
                # keep waiting only for batches already running: they finish and persist
                pending = {f: b for f, b in pending.items() if not f.cancel()}
    finally:
        for future in pending:
            future.cancel()
        writer.flush()
    if failure is not None:
        raise failure


def run_sweep(
    conditions: Sequence[Mapping[str, Any]],
    trial_fn: TrialFn,
    out_dir: str | os.PathLike,
    executor: cf.Executor | None = None,
    progress: bool = True,
    *,
    batch_size: int = 1,
    sort_by: Sequence[str] = DEFAULT_SORT,
    flush_s: float = 0.0,
    max_pending: int = DEFAULT_MAX_PENDING,
) -> pd.DataFrame:
    """Run ``trial_fn`` once per condition and return the consolidated trial table.

    Parameters
    ----------
    conditions:
        Flat dicts of JSON scalars, each with an int ``seed``; no two may be equal.
    trial_fn:
        Picklable top-level function ``cfg -> metrics`` (see the module docstring).
    out_dir:
        Output directory (created); receives ``parts/`` and ``trials.parquet``.
    executor:
        ``None`` runs serially in this process; otherwise any
        :class:`concurrent.futures.Executor`, e.g. ``ProcessPoolExecutor(4)`` or
        ``dask.distributed.Client(address).get_executor()``. It is not shut down here.
    progress:
        Show a rich progress bar on stderr (only when stderr is a terminal).
    batch_size:
        Trials per executor task and per part file (>= 1). Larger batches cut the
        per-task overhead for very short trials; finished trials of a batch are written
        when the batch ends, so an interruption can lose at most the running batches.
    sort_by:
        Column order of the stable row sort; ``trial_id`` is always the last key.
    flush_s:
        0 (default): write every finished batch at once. > 0: collect finished trials
        and write them at most ``flush_s`` seconds after the first of them finished, and
        whenever the sweep ends (normally, by a failure or by Ctrl-C); a hard kill can
        lose the trials of the last ``flush_s`` seconds. Results do not depend on it.
    max_pending:
        Batches submitted to ``executor`` and not yet collected, at most (1 to
        :data:`MAX_PENDING`; default :data:`DEFAULT_MAX_PENDING`). The parent's memory
        for the running sweep is bounded by it, not by the number of trials; it should
        be a few times the executor's worker count so that no worker waits for work.
        Results do not depend on it.

    Returns
    -------
    pandas.DataFrame
        ``trial_id``, the condition columns, then the metric columns (alphabetical),
        exactly as stored in ``out_dir/trials.parquet``.

    Raises
    ------
    ValueError
        Bad conditions (not dicts, missing seed, non-scalar values, duplicates), bad
        ``batch_size``/``flush_s``/``executor``, or an unpicklable ``trial_fn`` with an
        executor.
    TrialError
        A trial raised or returned a bad result; finished trials stay persisted.
    """
    conds = _validated_conditions(conditions)
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"batch_size must be an int >= 1, got {batch_size!r}")
    if (isinstance(flush_s, bool) or not isinstance(flush_s, (int, float))
            or not math.isfinite(flush_s) or flush_s < 0.0):
        raise ValueError(f"flush_s must be a finite number >= 0, got {flush_s!r}")
    if (isinstance(max_pending, bool) or not isinstance(max_pending, int)
            or not 1 <= max_pending <= MAX_PENDING):
        raise ValueError(f"max_pending must be an int from 1 to {MAX_PENDING}, got {max_pending!r}")
    if executor is not None and not isinstance(executor, cf.Executor):
        raise ValueError(
            f"executor must be a concurrent.futures.Executor or None, got {executor!r}"
        )
    if not callable(trial_fn):
        raise ValueError(f"trial_fn must be callable, got {trial_fn!r}")
    out = Path(out_dir)
    parts = out / PARTS_DIR
    parts.mkdir(parents=True, exist_ok=True)
    by_id = dict(conds)
    done = _done_ids(parts)
    todo = [(tid, condition) for tid, condition in conds if tid not in done]
    batches = _batches(todo, batch_size)
    with _progress_bar(len(conds), len(conds) - len(todo), progress) as advance:
        writer = _Writer(parts, by_id, float(flush_s), advance)
        if executor is None:
            _run_serial(trial_fn, batches, writer)
        else:
            _run_executor(trial_fn, batches, writer, executor, max_pending)
    return _consolidate(out, parts, conds, sort_by)
