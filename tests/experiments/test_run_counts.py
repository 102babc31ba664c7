"""run_experiment's count of the trials it ran: all of a new run, none of a finished one."""

from __future__ import annotations

from mdteleop.experiments.run import ExperimentA, run_experiment

SPEC = ExperimentA(repetitions=1, delays_s=(0.2,), velocities_m_per_s=(0.2,),
                   limits_m=(0.0, 0.03))


def test_new_run_counts_every_trial_and_a_resumed_one_none(tmp_path):
    first = run_experiment(SPEC, tmp_path, None, progress=False)
    assert first.n_trials == len(SPEC.conditions()) == 2
    assert first.n_new == 2
    again = run_experiment(SPEC, tmp_path, None, progress=False)
    assert again.n_new == 0
    assert again.trials.equals(first.trials)


def test_resume_with_more_repetitions_counts_only_the_new_trials(tmp_path):
    run_experiment(SPEC, tmp_path, None, progress=False)
    bigger = ExperimentA(repetitions=2, delays_s=SPEC.delays_s,
                         velocities_m_per_s=SPEC.velocities_m_per_s, limits_m=SPEC.limits_m)
    run = run_experiment(bigger, tmp_path, None, progress=False)
    assert run.n_trials == 4
    assert run.n_new == 2
