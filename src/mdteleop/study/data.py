"""A study's output directory: never lose a participant's data (SPEC §9).

Layout (BIDS-like; labels are letters and digits only)::

    DIR/study.json                                   experiment, seed, shortening, version
    DIR/participants.tsv (+ participants.json)       pseudonymous IDs only, no names
    DIR/sub-<ID>/beh/sub-<ID>_task-<a|b>_plan.json   the plan, written before the first round
    DIR/sub-<ID>/beh/sub-<ID>_task-<a|b>_beh.tsv     one row per round (+ _beh.json sidecar)
    DIR/sub-<ID>/beh/sub-<ID>_task-b_desc-preference_beh.tsv (+ .json)   one row per session (B)
    DIR/sub-<ID>/beh/sub-<ID>_task-<a|b>_run-<NNN>_<op|top>.mcap        raw log per round
    DIR/sub-<ID>/beh/sub-<ID>_task-<a|b>_journal.jsonl                   round starts (resume)

Durability: every row is appended with one ``write`` and ``fsync``-ed (file and directory)
before the protocol goes on; the plan, ``study.json`` and ``participants.tsv`` are written
atomically (temporary file, fsync, rename, fsync of the directory). A round's row is written
when the round *and its questions* end; before it starts, the journal records the start. On
``--resume`` every round that started but has no row gets a row with ``status=aborted`` (the
reason in ``note``) and runs again; completed rounds are never repeated or overwritten. A row
torn by a power loss (no final newline) is cut off and recorded as aborted.

Every check (:func:`open_study`) runs before anything in DIR is created or changed, so bad
input leaves DIR untouched.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["StudyDir", "StudyError", "open_study", "read_tsv", "STUDY_FILE", "ID_PATTERN"]

STUDY_FILE = "study.json"
STUDY_TOOL = "mdteleop study"
STUDY_FORMAT = 1
ID_PATTERN = re.compile(r"^[A-Za-z0-9]{1,32}$")
PARTICIPANT_COLUMNS = ("participant_id", "number", "task", "device", "created_utc")
PARTICIPANTS_SIDECAR = {
    "participant_id": {"Description": "pseudonymous participant label (letters and digits; never a name). "
                                      "Consent records are kept apart from the data, by the lab."},
    "number": {"Description": "0-based order of arrival; selects the row of the balanced Latin square"},
    "task": {"Description": "experiment of the paper (§4.1 A: naturalness vs. shift limit; §4.2 B: liver task)",
             "Levels": {"a": "Experiment A", "b": "Experiment B"}},
    "device": {"Description": "master device used (pointer, sim, forcedimension, openhaptics or module:Class)"},
    "created_utc": {"Description": "when the participant's plan was written (ISO 8601, UTC)"},
}


class StudyError(ValueError):
    """Bad input about the study directory: one line, exit 2, nothing touched."""


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def _cell(v: Any) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "n/a" if not math.isfinite(v) else repr(v)
    text = str(v)
    return text.replace("\t", " ").replace("\n", " ").replace("\r", " ")


def read_tsv(path: Path) -> list[dict[str, str]]:
    """Rows of a TSV file with complete lines only (a torn last line is left out)."""
    text = Path(path).read_text(encoding="utf-8")
    if not text:
        return []
    if not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
    reader = csv.DictReader(io.StringIO(text), delimiter="\t", quoting=csv.QUOTE_NONE)
    return list(reader)


class TsvAppender:
    """One TSV file: header once, then rows appended and fsynced one by one."""

    def __init__(self, path: Path, columns: list[str]) -> None:
        self.path = path
        self.columns = list(columns)
        if path.exists():
            raw = path.read_bytes()
            if raw and not raw.endswith(b"\n"):  # torn by a power loss: drop the partial row
                with open(path, "r+b") as fh:
                    fh.truncate(raw.rfind(b"\n") + 1)
                    fh.flush()
                    os.fsync(fh.fileno())
            header = path.read_text(encoding="utf-8").split("\n", 1)[0].split("\t")
            if header != self.columns and header != [""]:
                raise StudyError(f"{path.name}: its columns differ from this version's; use another --out")
        if not path.exists() or path.stat().st_size == 0:
            self._append("\t".join(self.columns) + "\n")

    def _append(self, line: str) -> None:
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            os.write(fd, line.encode("utf-8"))
            os.fsync(fd)
        finally:
            os.close(fd)
        _fsync_dir(self.path.parent)

    def append(self, row: dict[str, Any]) -> None:
        unknown = set(row) - set(self.columns)
        if unknown:
            raise ValueError(f"row has unknown column(s) {sorted(unknown)}")
        self._append("\t".join(_cell(row.get(c)) for c in self.columns) + "\n")

    def rows(self) -> list[dict[str, str]]:
        return read_tsv(self.path)


def _version() -> str:
    from mdteleop import __version__
    return __version__


@dataclass
class StudyDir:
    """An opened study directory for one participant (see the module docstring)."""

    root: Path
    experiment: str
    participant: str
    number: int
    seed: int
    resume: bool
    study: dict

    @property
    def beh(self) -> Path:
        return self.root / f"sub-{self.participant}" / "beh"

    def name(self, suffix: str) -> Path:
        return self.beh / f"sub-{self.participant}_task-{self.experiment}_{suffix}"

    @property
    def plan_path(self) -> Path:
        return self.name("plan.json")

    @property
    def tsv_path(self) -> Path:
        return self.name("beh.tsv")

    @property
    def pref_path(self) -> Path:
        return self.name("desc-preference_beh.tsv")

    @property
    def journal_path(self) -> Path:
        return self.name("journal.jsonl")

    def mcap_path(self, index: int, attempt: int, station: str) -> Path:
        return self.name(f"run-{index + 1:03d}_rec-{attempt}_{station}.mcap")

    def journal(self, event: dict) -> None:
        line = json.dumps({"t_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), **event}) + "\n"
        fd = os.open(self.journal_path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            os.write(fd, line.encode())
            os.fsync(fd)
        finally:
            os.close(fd)

    def journal_events(self) -> list[dict]:
        if not self.journal_path.exists():
            return []
        out = []
        for line in self.journal_path.read_text().splitlines():
            try:
                out.append(json.loads(line))
            except ValueError:
                continue  # a torn last line
        return out


def _read_json(path: Path, what: str) -> dict:
    try:
        d = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise StudyError(f"{what} {str(path.name)!r} is unreadable ({e.__class__.__name__}); not a study directory") from None
    if not isinstance(d, dict):
        raise StudyError(f"{what} {str(path.name)!r} is not a JSON object")
    return d


def open_study(out: str | os.PathLike, experiment: str, participant: str, *, seed: int, resume: bool,
               device: str, rounds: int | None, sessions: int | None, plan_fn=None) -> StudyDir:
    """Check ``out`` for this participant and (``create``) set it up. ``StudyError`` (nothing
    touched) for: a bad ID, a duplicate ID without ``--resume``, an unknown ID with ``--resume``,
    a directory of another study or plan, or a path that is not a directory."""
    if not isinstance(participant, str) or not ID_PATTERN.match(participant):
        raise StudyError(f"--participant {participant!r}: use 1-32 letters and digits only (a pseudonym such as "
                         "S01, never a name)")
    root = Path(out)
    if root.exists() and not root.is_dir():
        raise StudyError(f"--out {str(out)!r} is not a directory")
    want = {"tool": STUDY_TOOL, "format": STUDY_FORMAT, "experiment": experiment, "seed": seed,
            "rounds_per_session": rounds, "sessions": sessions}
    study_file = root / STUDY_FILE
    existing = None
    if root.is_dir() and any(root.iterdir()):
        if not study_file.exists():
            raise StudyError(f"--out {str(out)!r} holds other files and no {STUDY_FILE}: not a study directory")
        existing = _read_json(study_file, "study file")
        if existing.get("tool") != STUDY_TOOL:
            raise StudyError(f"--out {str(out)!r} is not a study directory ({STUDY_FILE} of {existing.get('tool')!r})")
        if existing.get("experiment") != experiment:
            raise StudyError(f"--out {str(out)!r} holds experiment {existing.get('experiment')!r}, not {experiment!r}")
        diff = [k for k in ("format", "seed", "rounds_per_session", "sessions") if existing.get(k) != want[k]]
        if diff:
            k = diff[0]
            raise StudyError(f"--out {str(out)!r} holds another plan: {k} {existing.get(k)!r} there, {want[k]!r} here")
    participants = []
    ptsv = root / "participants.tsv"
    if ptsv.exists():
        participants = read_tsv(ptsv)
    ids = [p["participant_id"] for p in participants]
    if participant in ids and not resume:
        raise StudyError(f"--participant {participant}: already in {str(out)!r}; add --resume to continue their study")
    if participant not in ids and resume:
        raise StudyError(f"--participant {participant}: not in {str(out)!r}, nothing to resume (drop --resume)")
    number = ids.index(participant) if participant in ids else len(ids)
    sd = StudyDir(root, experiment, participant, number, seed, resume, existing or {**want, "mdteleop_version": _version()})
    if resume and not sd.plan_path.exists():
        raise StudyError(f"--participant {participant}: no plan in {str(out)!r}; cannot resume")
    plan = None
    if plan_fn is not None and not resume:
        plan = plan_fn(number)  # may raise ValueError (bad shortening): before anything is written
    if plan_fn is None:
        return sd
    root.mkdir(parents=True, exist_ok=True)
    if existing is None:
        write_atomic(study_file, json.dumps(sd.study, indent=2) + "\n")
    sd.beh.mkdir(parents=True, exist_ok=True)
    if plan is not None:  # the plan first: a participant listed always has one
        write_atomic(sd.plan_path, json.dumps({**plan, "mdteleop_version": _version()}, indent=1) + "\n")
    if participant not in ids:
        participants.append({"participant_id": participant, "number": str(number), "task": experiment, "device": device,
                             "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})
        text = "\t".join(PARTICIPANT_COLUMNS) + "\n" + "".join(
            "\t".join(_cell(p.get(c)) for c in PARTICIPANT_COLUMNS) + "\n" for p in participants)
        write_atomic(ptsv, text)
        side = root / "participants.json"
        if not side.exists():
            write_atomic(side, json.dumps(PARTICIPANTS_SIDECAR, indent=2) + "\n")
    return sd
