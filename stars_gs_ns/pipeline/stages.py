"""The stage runner every chain of commands goes through (`stars-gs demo`, `benchmark`, `train`).

A chain is a list of :class:`Stage`: a name, the work, and what decides whether earlier output can
stand in for the work -- the stage's key (a `utils.fingerprint.config_key` of its inputs and
options), the record that keeps the key beside the output, and an `ok` check that the output is
still on disk. :func:`run_stages` runs them in order: a stage whose record holds its key and whose
output passes `ok` is not run again and its recorded result is handed on, so rerunning a command
resumes it. A stage's work, key and banner may depend on the results of the stages before it
(each gets the results so far, by stage name).

Records:

- :class:`StageTable`: the ``stages`` table of a JSON manifest (state, key, started, seconds,
  result per stage), saved atomically before and after every stage (`stars-gs train`'s run.json);
- :class:`RowFile`: one JSON file that is the result itself, its ``key`` field inside
  (a benchmark cell's train.json, geometry.json), written atomically when the stage is done;
- :class:`OnDisk`: output whose check on disk decides, entered in a stage table when found;
- :class:`FileExists`: output that carries no key (a generated scene: its ground truth is there);
- :data:`ALWAYS`: nothing is recorded and the stage always runs (work that keeps its own records,
  such as the regions of a site, or that is cheap).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, Optional, Protocol, Sequence, Set, Tuple, Union

from stars_gs_ns.utils.atomic import atomic_write_text

Results = Dict[str, Any]
"""The results of the stages run (or reused) so far, by stage name."""

STALE_NOTE = "its output is missing or changed; rebuilding it"


class Record(Protocol):
    """Where a stage's key and result are kept between runs."""

    def recorded(self, name: str, key: Optional[str]) -> Tuple[bool, Any]:
        """(whether the stage was done under `key`, its result then)."""

    def started(self, name: str, key: Optional[str]) -> None:
        """The stage is about to run."""

    def finished(self, name: str, key: Optional[str], result: Any, seconds: float) -> None:
        """The stage ran; `result` is what it returned."""

    def skipped(self, name: str, reason: str) -> None:
        """The stage was not run, for `reason`."""


class _Always:
    """No record: the stage always runs."""

    def recorded(self, name, key):
        return False, None

    def started(self, name, key):
        pass

    def finished(self, name, key, result, seconds):
        pass

    def skipped(self, name, reason):
        pass


ALWAYS: Record = _Always()


@dataclass(frozen=True)
class FileExists(_Always):
    """Output without a key: the stage is done when `path` exists (its result is `path`)."""

    path: Path

    def recorded(self, name, key):
        return self.path.exists(), self.path


@dataclass(frozen=True)
class RowFile(_Always):
    """A JSON file that is the stage's result (a dict with its ``key``): reused when the key matches,
    written atomically when the stage returns."""

    path: Path

    def recorded(self, name, key):
        row = read_json(self.path)
        return (key is not None and bool(row) and row.get("key") == key), row

    def finished(self, name, key, result, seconds):
        atomic_write_text(self.path, json.dumps(result, indent=1))


class StageTable:
    """A JSON manifest whose ``stages`` table records each stage: read once, mutated in memory and
    written atomically on every `save()`."""

    def __init__(self, path: Path, doc: Optional[dict] = None):
        self.path = Path(path)
        self.doc = {} if doc is None else doc
        self.doc.setdefault("stages", {})

    def stage(self, name: str) -> dict:
        return self.doc["stages"].setdefault(name, {"state": "pending"})

    def save(self) -> None:
        atomic_write_text(self.path, json.dumps(self.doc, indent=1))

    def recorded(self, name, key):
        st = self.stage(name)
        return (key is not None and st.get("state") == "done" and st.get("key") == key), st.get("result")

    def started(self, name, key):
        self.stage(name).update(state="running", key=key, started=time.strftime("%Y-%m-%dT%H:%M:%S"))
        self.save()

    def finished(self, name, key, result, seconds):
        self.stage(name).update(state="done", seconds=round(seconds, 2), result=result)
        self.save()

    def skipped(self, name, reason):
        self.stage(name).update(state="skipped", reason=reason)
        self.save()


class OnDisk:
    """A record for output that a check on disk decides, whoever wrote it (a partition written by
    `stars-gs partition` into a run's folder counts): when the check passes, the stage is entered in
    `table` as done under its key; else it runs and `table` records it."""

    def __init__(self, table: StageTable, check: Callable[[], bool], result: Any):
        self.table, self.check, self.result = table, check, result

    def recorded(self, name, key):
        if not self.check():
            return False, None
        st = self.table.stage(name)
        if st.get("state") != "done":
            st.update(state="done", key=key, result=self.result)
            self.table.save()
        return True, self.result

    def started(self, name, key):
        self.table.started(name, key)

    def finished(self, name, key, result, seconds):
        self.table.finished(name, key, result, seconds)

    def skipped(self, name, reason):
        self.table.skipped(name, reason)


Lazy = Union[str, Callable[[Results], Optional[str]], None]
"""A text given as it is, or as a function of the results of the stages before."""


@dataclass(frozen=True)
class Stage:
    """One step of a chain."""

    name: str
    run: Callable[[Results], Any]
    """The work: gets the results so far, returns this stage's result (what its record keeps)."""
    key: Lazy = None
    """What the output depends on (a config_key), or a function of the results so far giving it;
    None: nothing to compare, only a key-less record (FileExists) can skip the work."""
    record: Optional[Record] = None
    """Where the key and result are kept; None: the record given to `run_stages`."""
    ok: Optional[Callable[[Any], bool]] = None
    """Whether a recorded result's output is still there (None: trust the record)."""
    skip: Optional[Callable[[Results], Optional[str]]] = None
    """A reason not to run the stage at all (recorded as skipped; its result is None), or None."""
    banner: Lazy = None
    """Printed before the work runs (not when its output is reused)."""
    stale_note: Optional[str] = STALE_NOTE
    """Printed as "NAME: NOTE" when a recorded result fails `ok`; None: silent."""


@dataclass
class StageRun:
    """What `run_stages` did: each stage's result, its seconds (reused ones: the check only) and
    which stages were reused instead of run."""

    results: Results = field(default_factory=dict)
    seconds: Dict[str, float] = field(default_factory=dict)
    reused: Set[str] = field(default_factory=set)

    def __getitem__(self, name: str) -> Any:
        return self.results[name]


def _resolve(value: Lazy, results: Results) -> Optional[str]:
    return value(results) if callable(value) else value


def run_stages(stages: Sequence[Stage], record: Record = ALWAYS,
               before: Optional[Callable[[Stage], None]] = None) -> StageRun:
    """Run `stages` in order, each unless its record shows it done under its key with its output
    there. `record` keeps the stages that name none; `before(stage)` is called before each stage
    is looked at (`stars-gs train` re-installs its SIGTERM handler there)."""
    run = StageRun()
    for stage in stages:
        if before is not None:
            before(stage)
        t0 = time.time()
        run.results[stage.name] = _run_one(stage, stage.record or record, run)
        run.seconds[stage.name] = time.time() - t0
    return run


def _run_one(stage: Stage, record: Record, run: StageRun) -> Any:
    results = run.results
    reason = stage.skip(results) if stage.skip is not None else None
    if reason is not None:
        record.skipped(stage.name, reason)
        return None
    key = _resolve(stage.key, results)
    done, result = record.recorded(stage.name, key)
    if done:
        if stage.ok is None or stage.ok(result):
            run.reused.add(stage.name)
            return result
        if stage.stale_note:
            print(f"{stage.name}: {stage.stale_note}")
    banner = _resolve(stage.banner, results)
    if banner:
        print(banner, flush=True)
    record.started(stage.name, key)
    t0 = time.time()
    result = stage.run(results)
    record.finished(stage.name, key, result, time.time() - t0)
    return result


def read_json(path: Path) -> Optional[Any]:
    """A JSON file's content, or None when it is missing or unreadable."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
