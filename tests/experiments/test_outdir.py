"""The output directory's manifest (run.json): resume only the same run, --force replaces."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from mdteleop.experiments.outdir import (
    MANIFEST_FILE,
    OutDirError,
    check_out_dir,
    prepare_out_dir,
    remove_run_files,
    run_plan,
)
from mdteleop.experiments.run import ExperimentA, ExperimentB

A = ExperimentA(repetitions=2, delays_s=(0.2,), velocities_m_per_s=(0.1, 0.35),
                limits_m=(0.0, 0.03))
B = ExperimentB(subjects=3, passes=1, delays_s=(0.05, 0.4), limits_m=(0.02, 0.05))

A_CHANGES = {"delays_s": (0.05,), "velocities_m_per_s": (0.1,), "limits_m": (0.0, 0.05),
             "stiffness_n_per_m": 3000.0, "k_init_n_per_m": 600.0, "jitter_s": 0.002,
             "loss": 0.01, "methods": ("mmt", "mdt", "mdt-dt"), "scene": "measured", "fps": 60.0,
             "max_duration_s": 10.0, "seed": 1}
B_CHANGES = {"delays_s": (0.05, 0.2), "limits_m": (0.02, 0.03),
             "stiffnesses_n_per_m": (100.0, 2500.0), "k_init_n_per_m": 500.0,
             "stiffness_draw": "permutation", "jitter_s": 0.002, "loss": 0.01,
             "methods": ("mmt", "mdt-dt"), "fps": 60.0, "max_duration_s": 30.0, "seed": 1}
LABELS = {"delays_s": "delays", "velocities_m_per_s": "velocities", "limits_m": "limits",
          "stiffness_n_per_m": "stiffness", "stiffnesses_n_per_m": "stiffness",
          "k_init_n_per_m": "k-init", "stiffness_draw": "stiffness-draw",
          "jitter_s": "jitter", "max_duration_s": "max-duration"}


def snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file()}


@pytest.mark.parametrize(("spec", "changes"), [(A, A_CHANGES), (B, B_CHANGES)])
def test_every_setting_but_the_counts_is_in_the_plan(spec, changes):
    fields = {f.name for f in dataclasses.fields(spec)}
    assert set(run_plan(spec)) == fields - set(spec.COUNT_FIELDS) - {"name"}
    assert set(changes) == set(run_plan(spec))  # the test below changes each of them


@pytest.mark.parametrize(("spec", "changes"), [(A, A_CHANGES), (B, B_CHANGES)])
def test_a_change_of_any_setting_is_refused_and_named(tmp_path, spec, changes):
    prepare_out_dir(spec, tmp_path)
    before = snapshot(tmp_path)
    for name, value in changes.items():
        other = dataclasses.replace(spec, **{name: value})
        with pytest.raises(OutDirError, match="differs in: ") as info:
            prepare_out_dir(other, tmp_path)
        message = str(info.value)
        assert "\n" not in message and f"experiment {spec.name.lower()}" in message
        assert message.split("differs in: ")[1].split(")")[0] == LABELS.get(name, name)
        assert snapshot(tmp_path) == before


def test_another_experiment_is_refused(tmp_path):
    prepare_out_dir(B, tmp_path, n_trials=24)
    with pytest.raises(OutDirError) as info:
        check_out_dir(A, tmp_path)
    assert str(info.value) == (
        f"--out: {str(tmp_path)!r} holds a different run (experiment b, 3 subjects, 1 pass, "
        "24 trials, seed 0; differs in: experiment) — choose another --out or pass --force "
        "to replace it")


def test_same_plan_resumes_and_more_subjects_extend(tmp_path):
    assert prepare_out_dir(B, tmp_path) == "fresh"
    manifest = (tmp_path / MANIFEST_FILE).read_bytes()
    # the same values after a unit conversion are the same plan
    same = dataclasses.replace(B, delays_s=(0.05000000000000001, 0.4))
    assert prepare_out_dir(same, tmp_path) == "resume"
    assert (tmp_path / MANIFEST_FILE).read_bytes() == manifest
    bigger = dataclasses.replace(B, subjects=5, passes=2)
    assert prepare_out_dir(bigger, tmp_path) == "extend"
    assert json.loads((tmp_path / MANIFEST_FILE).read_text())["counts"] == {
        "subjects": 5, "passes": 2}
    with pytest.raises(OutDirError, match=r"differs in: subjects \(3 asked, 5 held\), "
                                          r"passes \(1 asked, 2 held\)"):
        check_out_dir(B, tmp_path)
    assert check_out_dir(B, tmp_path, force=True) == "replace"


def test_older_layout_and_foreign_manifests(tmp_path):
    (tmp_path / "parts").mkdir()
    assert check_out_dir(A, tmp_path) == "fresh"  # an empty parts/ holds nothing
    (tmp_path / "trials.parquet").write_bytes(b"old")
    with pytest.raises(OutDirError, match="older layout"):
        check_out_dir(A, tmp_path)
    assert check_out_dir(A, tmp_path, force=True) == "replace"
    (tmp_path / MANIFEST_FILE).write_text('{"name": "somebody else\'s"}')
    for force in (False, True):  # not ours: never replaced
        with pytest.raises(OutDirError, match="did not write"):
            check_out_dir(A, tmp_path, force=force)
    (tmp_path / MANIFEST_FILE).write_text("{trunc")
    with pytest.raises(OutDirError, match="unreadable"):
        check_out_dir(A, tmp_path, force=True)
    path = tmp_path / "file"
    path.write_text("x")
    with pytest.raises(OutDirError, match="not a directory"):
        check_out_dir(A, path)


def test_force_removes_only_the_files_we_write(tmp_path):
    prepare_out_dir(B, tmp_path)
    ours = ["trials.parquet", "report.md", "parts/part-0123abcd.parquet",
            "parts/.part-0123.parquet.ab12.tmp", "figures/experiment_b.png",
            "figures/experiment_b.svg", "figures/compromise.png", "figures/experiment_a_mdt_dt.png",
            "figures/compromise_mdt_dt.svg", "figures/experiment_b_mdt_dt.png"]
    theirs = ["notes.txt", "report.md.bak", "figures/sketch.png", "parts/README",
              "sub/trials.parquet"]
    for name in ours + theirs:
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(name)
    assert prepare_out_dir(A, tmp_path, force=True) == "replace"
    assert sorted(snapshot(tmp_path)) == sorted([*theirs, MANIFEST_FILE])
    assert json.loads((tmp_path / MANIFEST_FILE).read_text())["experiment"] == "A"
    for name in theirs:
        (tmp_path / name).unlink()
    removed = remove_run_files(tmp_path)
    assert [p.name for p in removed] == [MANIFEST_FILE]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sub"]  # empty parts/, figures/ go


def test_methods_are_kept_in_one_order_so_the_plan_does_not_depend_on_typing():
    one = dataclasses.replace(A, methods=("mdt-dt", "mmt", "mdt"))
    assert one.methods == ("mmt", "mdt", "mdt-dt")
    assert run_plan(one) == run_plan(dataclasses.replace(A, methods=("mmt", "mdt", "mdt-dt")))
    with pytest.raises(ValueError, match="'mdt-xt' is not one of mmt, mdt, mdt-dt"):
        dataclasses.replace(A, methods=("mmt", "mdt-xt"))
    with pytest.raises(ValueError, match="scene must be one of"):
        dataclasses.replace(A, scene="real")


def _format1_manifest(tmp_path: Path, spec, include_dt: bool) -> None:
    """A run.json as the version before the three methods wrote it."""
    prepare_out_dir(spec, tmp_path, n_trials=24)
    manifest = json.loads((tmp_path / MANIFEST_FILE).read_text())
    manifest["format"] = 1
    plan = manifest["plan"]
    plan.pop("methods")
    plan.pop("scene", None)
    plan["include_dt"] = include_dt
    (tmp_path / MANIFEST_FILE).write_text(json.dumps(manifest))
    (tmp_path / "trials.parquet").write_bytes(b"old trials")


@pytest.mark.parametrize(("spec", "include_dt", "flags"), [
    (A, True, "its MDT compensated T̂d + Δt, today's method mdt-dt: rerun it with --scene measured "
              "--methods mmt,mdt-dt"),
    (A, False, "its MDT compensated T̂d only (--no-dt), today's method mdt: rerun it with --scene "
               "measured (its MMT trials get other seeds)"),
    (B, True, "its MDT compensated T̂d + Δt, today's method mdt-dt: rerun it with --methods mmt,mdt-dt"),
    (B, False, "its MDT compensated T̂d only (--no-dt), today's method mdt: rerun it with the default "
               "options (its MMT trials get other seeds)"),
])
def test_a_run_of_the_version_before_the_methods_is_refused_naming_its_flags(tmp_path, spec, include_dt,
                                                                            flags):
    _format1_manifest(tmp_path, spec, include_dt)
    before = snapshot(tmp_path)
    for same_counts in (spec, dataclasses.replace(spec, methods=("mmt", "mdt-dt"))):
        with pytest.raises(OutDirError) as info:
            prepare_out_dir(same_counts, tmp_path)
        message = str(info.value)
        assert "\n" not in message and "holds a run of an earlier mdteleop" in message
        assert flags in message and message.endswith("choose another --out or pass --force to replace it")
    assert snapshot(tmp_path) == before  # refused: nothing touched, never mixed
    assert prepare_out_dir(spec, tmp_path, force=True) == "replace"
    assert json.loads((tmp_path / MANIFEST_FILE).read_text())["format"] == 2
    assert not (tmp_path / "trials.parquet").exists()
