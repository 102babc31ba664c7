"""Output files of the commands: checked before any work, written atomically.

Every command that writes a result file (``simulate --json/--plot``, ``op --json``) checks
the path up front, so a run of minutes never ends in a traceback about its output, and
never replaces a file that exists unless ``--force`` says so (a result already written
is data; losing it silently is the worst outcome). Errors are one line naming the flag
and the path (``UsageError``: exit status 2).
"""

from __future__ import annotations

import json
import os
from pathlib import Path


class OutputPathError(ValueError):
    """An output path that cannot or must not be written (one-line message)."""


def check_output(path: str | os.PathLike[str], flag: str, *, force: bool = False,
                 suffixes: tuple[str, ...] | None = None) -> Path:
    """Validate an output file path before the work that produces it.

    Refuses: a directory; an existing file unless ``force``; a parent directory that does not
    exist (directories are never created: a mistyped path must not scatter them), is a file or
    is not writable; a suffix outside ``suffixes`` (lower-case, with the dot) when given.
    """
    p = Path(path)
    if p.is_dir():
        raise OutputPathError(f"{flag}: {str(p)!r} is a directory")
    if suffixes is not None and p.suffix.lower() not in suffixes:
        raise OutputPathError(f"{flag}: {str(p)!r} has an unsupported format {p.suffix or '(none)'!r} "
                              f"(use {', '.join(suffixes)})")
    if p.exists() and not force:
        raise OutputPathError(f"{flag}: {str(p)!r} exists (pass --force to overwrite it)")
    if p.exists() and not os.access(p, os.W_OK):
        raise OutputPathError(f"{flag}: {str(p)!r} is not writable")
    anc = p.parent
    if not anc.exists():
        raise OutputPathError(f"{flag}: cannot write {str(p)!r}: directory {str(anc)!r} does not exist (create it first)")
    if not anc.is_dir():
        raise OutputPathError(f"{flag}: cannot create {str(p)!r}: {str(anc)!r} is not a directory")
    # a real creation probe: os.access says yes to root on /proc and on read-only mounts
    probe = anc / f".{p.name}.{os.getpid()}.probe"
    try:
        os.close(os.open(probe, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600))
        os.unlink(probe)
    except OSError as e:
        raise OutputPathError(f"{flag}: cannot create {str(p)!r}: {e.strerror or e}") from None
    return p


def write_json_atomic(path: str | os.PathLike[str], payload: dict) -> Path:
    """Write ``payload`` as indented JSON (non-finite floats refused) via a temporary file and rename,
    so a reader never sees a half-written file and an interrupted write leaves the old one."""
    p = Path(path)
    text = json.dumps(payload, sort_keys=True, indent=2, allow_nan=False)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(text + "\n")
        tmp.replace(p)
    finally:
        if tmp.exists():
            tmp.unlink()
    return p
