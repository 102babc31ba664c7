"""The output directory of an experiment run: a manifest, resume only into the same run.

:func:`prepare_out_dir` runs before any trial. It writes ``out_dir/run.json``, the
*manifest*: the experiment, the package version, the *plan* (every setting of the
:class:`~mdteleop.experiments.run.ExperimentA`/``ExperimentB`` that changes which trials
run or their results: delays, limits, velocities, methods, scene, stiffnesses, priors,
jitter, loss, fps, trial cap, base seed, ...; SI, canonical JSON) with its hash, the
*counts* (repetitions; subjects and passes) and the spec's readable settings.

Why the counts are apart from the plan: a trial's seed and id come from the base seed and
its condition's identity (:func:`~mdteleop.experiments.sweep.trial_seed`,
:func:`~mdteleop.experiments.sweep.trial_id`), never from the number of subjects, so a
run with more repetitions/subjects/passes holds every trial of the smaller one unchanged
and only adds new ones. Hence, on a later run into the same directory:

* same experiment and plan, counts equal or larger: resume (finished trials are not run
  again) and extend; the manifest records the larger counts;
* anything else (another experiment, a plan that differs in any setting, fewer subjects
  than the directory holds, or an older layout: ``trials.parquet`` or part files but no
  manifest): :class:`OutDirError` naming what differs, and nothing in the directory is
  touched;
* a manifest of format 1 (before the methods ``mdt``/``mdt-dt`` and the virtual scene of
  Experiment A, when a flag ``include_dt`` said whether MDT compensated T̂d + Δt): refused
  too, naming the options that rerun its protocol today (:func:`legacy_flags`), since its
  trials have other condition fields and would otherwise be mixed with new ones;
* ``force=True``: the files this package writes there (``run.json``, ``trials.parquet``,
  ``parts/part-*.parquet``, ``report.md``, the report's figures) are removed and the run
  starts fresh; every other file stays.

The package version is recorded for reference but is not part of the plan.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import uuid
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from .sweep import PARTS_DIR, TRIALS_FILE, canonical_json

__all__ = [
    "MANIFEST_FILE",
    "OutDirError",
    "check_out_dir",
    "legacy_flags",
    "manifest_for",
    "prepare_out_dir",
    "remove_run_files",
    "run_counts",
    "run_plan",
]

MANIFEST_FILE = "run.json"
"""Manifest of the run inside ``out_dir``."""
_TOOL = "mdteleop experiment"
_FORMAT = 2  # 2: methods mmt/mdt/mdt-dt and the scene; 1: include_dt
_REPORT_FILE = "report.md"  # mdteleop.report.markdown.REPORT_FILE
_FIGURES_DIR = "figures"  # mdteleop.report.markdown.FIGURES_DIR
_FIGURE_STEMS = ("experiment_a", "compromise", "experiment_b", "experiment_a_mdt_dt", "compromise_mdt_dt",
                 "experiment_b_mdt_dt")  # mdteleop.report.figures.FIGURE_STEMS
_NOT_PLAN = ("name",)
# option names of the settings, for the "differs in" list
_LABELS = {
    "delays_s": "delays", "velocities_m_per_s": "velocities", "limits_m": "limits",
    "stiffness_n_per_m": "stiffness", "stiffnesses_n_per_m": "stiffness",
    "k_init_n_per_m": "k-init", "stiffness_draw": "stiffness-draw", "jitter_s": "jitter",
    "methods": "methods", "scene": "scene", "max_duration_s": "max-duration",
}

_ABSENT = object()
_COUNT_ORDER = {"repetitions": 0, "subjects": 1, "passes": 2}
_SINGULAR = {"repetitions": "repetition", "subjects": "subject", "passes": "pass"}


class OutDirError(ValueError):
    """The output directory holds another run (one-line message; nothing was touched)."""


# --------------------------------------------------------------------------- manifest


def _canonical(value: Any, what: str) -> Any:
    return json.loads(canonical_json(value, what))


def run_counts(spec) -> dict[str, int]:
    """The spec's count fields (``spec.COUNT_FIELDS``: repetitions; subjects, passes)."""
    return {name: int(getattr(spec, name)) for name in spec.COUNT_FIELDS}


def run_plan(spec) -> dict[str, Any]:
    """Every field of the spec except the counts, canonical (SI, rounded floats)."""
    skip = {*spec.COUNT_FIELDS, *_NOT_PLAN}
    plan = {f.name: getattr(spec, f.name) for f in dataclasses.fields(spec) if f.name not in skip}
    return _canonical(plan, "plan")


def _plan_hash(experiment: str, plan: Mapping[str, Any]) -> str:
    text = canonical_json({"experiment": experiment, "plan": dict(plan)}, "plan")
    return hashlib.blake2b(text.encode(), digest_size=10).hexdigest()


def manifest_for(spec, n_trials: int | None = None) -> dict[str, Any]:
    """The manifest (``run.json`` content) of a run of ``spec``."""
    from mdteleop import __version__

    plan = run_plan(spec)
    out = {
        "tool": _TOOL,
        "format": _FORMAT,
        "experiment": spec.name,
        "mdteleop_version": __version__,
        "plan_hash": _plan_hash(spec.name, plan),
        "plan": plan,
        "counts": run_counts(spec),
        "settings": dict(spec.settings()),
    }
    if n_trials is not None:
        out["n_trials"] = int(n_trials)
    return out


def _write_manifest(out: Path, manifest: Mapping[str, Any]) -> None:
    text = json.dumps(manifest, indent=2, sort_keys=True, ensure_ascii=False, allow_nan=False)
    path = out / MANIFEST_FILE
    tmp = out / f".{MANIFEST_FILE}.{uuid.uuid4().hex}.tmp"
    try:
        with open(tmp, "w", encoding="utf-8") as handle:
            handle.write(text + "\n")
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _read_manifest(path: Path) -> dict[str, Any]:
    """The manifest at ``path``; ValueError if it is not one of ours."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"an unreadable {MANIFEST_FILE} ({type(exc).__name__})") from None
    if not isinstance(data, dict) or data.get("tool") != _TOOL:
        raise ValueError(f"a {MANIFEST_FILE} that mdteleop did not write")
    for key, kind in (("experiment", str), ("plan_hash", str), ("plan", dict),
                      ("counts", dict)):
        if not isinstance(data.get(key), kind):
            raise ValueError(f"a {MANIFEST_FILE} without a valid {key!r}")
    return data


# --------------------------------------------------------------------------- checks


def _describe(manifest: Mapping[str, Any]) -> str:
    """``experiment b, 100 subjects, 2 passes, 1600 trials, seed 0``."""
    parts = [f"experiment {str(manifest['experiment']).lower()}"]
    counts = sorted(manifest["counts"].items(), key=lambda item: _COUNT_ORDER.get(item[0], 9))
    parts += [f"{value} {_SINGULAR.get(name, name) if value == 1 else name}"
              for name, value in counts]
    if isinstance(manifest.get("n_trials"), int):
        parts.append(f"{manifest['n_trials']} trials")
    if "seed" in manifest["plan"]:
        parts.append(f"seed {manifest['plan']['seed']}")
    return ", ".join(parts)


def legacy_flags(manifest: Mapping[str, Any]) -> str:
    """For a format-1 manifest: what its MDT did and the options that run that protocol now.

    Format 1 had two methods and a flag ``include_dt`` (MDT over T̂d + Δt, the default, or
    over T̂d only with ``--no-dt``), and Experiment A's stiffness was measured like B's.
    Today ``mdt`` is the paper's (T̂d only), ``mdt-dt`` the former default, and A runs in the
    virtual scene unless ``--scene measured``. Trials of ``mdt-dt`` and of ``mdt`` keep the
    seeds of the former default MDT and ``--no-dt`` MDT trials (and MMT those of the former
    default), :func:`~mdteleop.experiments.protocols.seed_identity`.
    """
    include_dt = manifest["plan"].get("include_dt", True) is not False
    a = str(manifest.get("experiment")).upper() == "A"
    scene = ["--scene measured"] if a else []
    if include_dt:
        return ("its MDT compensated T̂d + Δt, today's method mdt-dt: rerun it with "
                + " ".join([*scene, "--methods mmt,mdt-dt"]))
    return ("its MDT compensated T̂d only (--no-dt), today's method mdt: rerun it with "
            + (" ".join(scene) if scene else "the default options")
            + " (its MMT trials get other seeds)")


def _label(key: str) -> str:
    return _LABELS.get(key, key)


def _differences(old: Mapping[str, Any], new: Mapping[str, Any]) -> list[str]:
    """What keeps ``new`` from resuming the run of manifest ``old`` ([] = it may)."""
    if old["experiment"] != new["experiment"]:
        return ["experiment"]
    differs: list[str] = []
    old_plan, new_plan = old["plan"], new["plan"]
    for key in [*new_plan, *(k for k in old_plan if k not in new_plan)]:
        if old_plan.get(key, _ABSENT) != new_plan.get(key, _ABSENT):
            label = _label(key)
            if label not in differs:
                differs.append(label)
    if not differs and old["plan_hash"] != new["plan_hash"]:
        differs.append("plan")
    for key, value in new["counts"].items():
        held = old["counts"].get(key)
        if not isinstance(held, int) or value < held:
            differs.append(f"{key} ({value} asked, {held} held)")
    return differs


def _has_results(out: Path) -> bool:
    """``out`` holds a trial table or part files of this package."""
    parts = out / PARTS_DIR
    return (out / TRIALS_FILE).is_file() or (
        parts.is_dir() and any(parts.glob("part-*.parquet")))


def check_out_dir(spec, out_dir: str | os.PathLike, *, force: bool = False,
                  flag: str = "--out", force_flag: str = "--force") -> str:
    """Decide what a run of ``spec`` into ``out_dir`` does; touches nothing.

    Returns ``"fresh"`` (no run there), ``"resume"`` (the same run), ``"extend"`` (the
    same plan with larger counts) or ``"replace"`` (any run there, with ``force``).
    Raises :class:`OutDirError` for another run without ``force``, and for a
    ``run.json`` that is unreadable or that this package did not write (even with
    ``force``: it is not known to be ours). ``flag`` and ``force_flag`` name the options
    in the message.
    """
    out = Path(out_dir)
    where = f"{flag}: {str(out)!r}"
    hint = f"choose another {flag} or pass {force_flag} to replace it"
    if out.exists() and not out.is_dir():
        raise OutDirError(f"{where} exists and is not a directory")
    path = out / MANIFEST_FILE
    if not out.is_dir() or not (path.exists() or path.is_symlink()):
        if not out.is_dir() or not _has_results(out):
            return "fresh"
        if force:
            return "replace"
        raise OutDirError(f"{where} holds results without a {MANIFEST_FILE} (an older "
                          f"layout; its plan is unknown) — {hint}")
    try:
        old = _read_manifest(path)
    except ValueError as exc:  # not ours to judge or remove, even with force
        raise OutDirError(f"{where} holds {exc} — choose another {flag} (or move that "
                          "file away)") from None
    if force:
        return "replace"
    if old.get("format", 1) == 1:
        raise OutDirError(f"{where} holds a run of an earlier mdteleop ({_describe(old)}); "
                          f"{legacy_flags(old)} — {hint}")
    new = manifest_for(spec)
    differs = _differences(old, new)
    if differs:
        raise OutDirError(f"{where} holds a different run ({_describe(old)}; differs in: "
                          f"{', '.join(differs)}) — {hint}")
    return "resume" if old["counts"] == new["counts"] else "extend"


def remove_run_files(out_dir: str | os.PathLike) -> list[Path]:
    """Remove the files this package writes into ``out_dir``; return them.

    ``run.json``, ``trials.parquet``, ``report.md``, ``parts/part-*.parquet``,
    ``figures/{experiment_a,compromise,experiment_b}[_mdt_dt].{png,svg}``, their temporary files,
    and ``parts/``/``figures/`` if that leaves them empty. Nothing else.
    """
    out = Path(out_dir)
    figures, parts = out / _FIGURES_DIR, out / PARTS_DIR
    candidates = [out / MANIFEST_FILE, out / TRIALS_FILE, out / _REPORT_FILE,
                  out / f".{_REPORT_FILE}.tmp"]
    candidates += sorted(out.glob(f".{MANIFEST_FILE}.*.tmp"))
    candidates += sorted(out.glob(f".{TRIALS_FILE}.*.tmp"))
    candidates += [figures / f"{stem}.{ext}" for stem in _FIGURE_STEMS for ext in ("png", "svg")]
    if parts.is_dir():
        candidates += sorted(parts.glob("part-*.parquet"))
        candidates += sorted(parts.glob(".part-*.parquet.*.tmp"))
    removed = []
    for path in candidates:
        if path.is_file() or path.is_symlink():
            path.unlink()
            removed.append(path)
    for folder in (parts, figures):
        if folder.is_dir() and not folder.is_symlink() and not any(folder.iterdir()):
            folder.rmdir()
    return removed


def prepare_out_dir(spec, out_dir: str | os.PathLike, *, force: bool = False,
                    n_trials: int | None = None, flag: str = "--out",
                    force_flag: str = "--force") -> str:
    """Check ``out_dir`` (:func:`check_out_dir`), then make it ready for the run.

    Before anything is written the directory is checked; on :class:`OutDirError` it is
    left untouched. ``"replace"`` removes the previous run's files
    (:func:`remove_run_files`). Then ``run.json`` is written (created, or updated with the
    larger counts of an extension). Returns the decision.
    """
    decision = check_out_dir(spec, out_dir, force=force, flag=flag, force_flag=force_flag)
    out = Path(out_dir)
    if decision == "replace":
        remove_run_files(out)
    out.mkdir(parents=True, exist_ok=True)
    manifest = manifest_for(spec, n_trials)
    path = out / MANIFEST_FILE
    if decision == "resume":
        old = _read_manifest(path)
        if n_trials is None and "n_trials" in old:
            manifest["n_trials"] = old["n_trials"]
        if {k: v for k, v in old.items() if k != "mdteleop_version"} == {
                k: v for k, v in manifest.items() if k != "mdteleop_version"}:
            return decision  # unchanged: leave the file (and its first version) as it is
        manifest["mdteleop_version"] = old.get("mdteleop_version", manifest["mdteleop_version"])
    _write_manifest(out, manifest)
    return decision
