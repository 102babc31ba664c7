"""The study protocol (paper §4.1.1, §4.2.1) as one sequence of steps, for people and for the
simulated operator alike.

:func:`run_study` walks the plan: instructions, A's zero-delay reference round or B's
training rounds, then the sessions (a break view before each), every round followed by its
questions (A: the 1-5 naturalness rating with the paper's five labels; B: the stiffness of
each area, then the S1 and S2 statements on 5-point Likert scales), B's preferred round after
each session, and the end. The *participant* does the rounds and answers the views: a person
at the console page (:mod:`mdteleop.study.live`) or the simulated operator
(:class:`SimParticipant`); the protocol, the data written and the checks are the same code.

Data (:mod:`mdteleop.study.data`): before a round the journal records its start; after its
questions the round's row (condition, metrics, answers, response times) is appended and
fsynced. A round that fails (tab closed, device lost, process killed) is recorded as aborted
and run again.
"""

from __future__ import annotations

import asyncio
import json
import math
import time
from collections.abc import Mapping
from typing import Any

from mdteleop.experiments.compromise import RATING_LABELS, rating_from_cost, trial_costs
from mdteleop.experiments.protocols import B_STIFFNESSES_N_PER_M, N_LIVER_AREAS
from mdteleop.experiments.trial import COUNT_METRICS, FLAG_METRICS, PACKET_FIELDS, SCALAR_METRICS, STREAMS
from mdteleop.sim.metrics import FORCE_LIMIT_N

from .data import StudyDir, TsvAppender

__all__ = ["RoundAborted", "SimParticipant", "beh_columns", "beh_sidecar", "run_study", "TIME_LIMIT_S",
           "FORCE_LIMIT_N", "STIFFNESS_LABELS", "LIKERT_LABELS"]

TIME_LIMIT_S = 15.0  # [s] B's task-time limit (paper §4.2.1)
STIFFNESS_LABELS = {100.0: "soft", 500.0: "medium", 2500.0: "hard"}  # [N/m] the liver's 1/5/25 N/cm
LIKERT_LABELS = {1: "strongly disagree", 2: "disagree", 3: "neither agree nor disagree", 4: "agree",
                 5: "strongly agree"}
S1 = "I completed the task required without any error."
S2 = "I had the feeling/sensation that the temporal synchrony between haptic and visual rendering was unnatural."
TEXT_MAX_CHARS = 500  # the comment box of the end page


MAX_ABORTS_IN_A_ROW = 3  # a round aborted this often in a row stops the study (resumable)


class StudyStopped(Exception):
    """The study cannot go on now (its reason); ``--resume`` continues it later."""


class RoundAborted(Exception):
    """A round cut off midway (its reason is recorded in the aborted row's ``note``)."""


# ---------------------------------------------------------------- columns and sidecar


def _n_areas(experiment: str) -> int:
    return 1 if experiment == "a" else N_LIVER_AREAS


def metric_columns(experiment: str) -> list[str]:
    """The metric columns of ``trials.parquet`` (:func:`~mdteleop.experiments.trial.flatten_metrics`)."""
    cols = [*SCALAR_METRICS, *FLAG_METRICS, *COUNT_METRICS]
    cols += [f"packets_{s}_{f}" for s in STREAMS for f in PACKET_FIELDS]
    for i in range(_n_areas(experiment)):
        cols += [f"stiffness_estimate_area{i}_n_per_m", f"estimation_time_area{i}_s", f"perceived_area{i}_n_per_m",
                 f"identified_area{i}_n_per_m", f"touch_max_force_area{i}_n"]
    return cols + ["force_errors", "max_contact_force_n"]


def condition_columns(experiment: str) -> list[str]:
    cols = ["method", "delay_s", "limit_m"]
    if experiment == "a":
        cols.append("velocity_m_per_s")
    else:
        cols += [f"stiffness_area{i}_n_per_m" for i in range(N_LIVER_AREAS)]
        cols += [f"k_init_area{i}_n_per_m" for i in range(N_LIVER_AREAS)]
    return cols + ["seed", "subject_seed"]


def response_columns(experiment: str) -> list[str]:
    if experiment == "a":
        return ["rating", "rating_rt_s"]
    return [*(f"answer_area{i}_n_per_m" for i in range(N_LIVER_AREAS)), "answer_rt_s", "answer_errors",
            "s1", "s2", "likert_rt_s"]


ID_COLUMNS = ["participant_id", "task", "phase", "index", "session", "pass", "round", "attempt", "status", "note",
              "device", "started_utc", "wall_duration_s"]


def beh_columns(experiment: str) -> list[str]:
    return [*ID_COLUMNS, *condition_columns(experiment), *metric_columns(experiment), *response_columns(experiment)]


PREF_COLUMNS = ["participant_id", "task", "session", "pass", "delay_s", "preferred_index", "preferred_method",
                "other_method", "preferred_rt_s", "note"]

_DESCRIPTIONS: dict[str, tuple[str, str | None]] = {
    "participant_id": ("pseudonymous participant label", None),
    "task": ("experiment (a or b)", None),
    "phase": ("reference (A: zero delay, shown first), training (B) or main (analysed)", None),
    "index": ("position of the round in the plan (0-based)", None),
    "session": ("main session (0-based; -1 before the main sessions)", None),
    "pass": ("B: pass over the delays (0 or 1); A: 0", None),
    "round": ("position of the round within its session (0-based)", None),
    "attempt": ("1 for a round's first run, 2.. for reruns after an aborted run", None),
    "status": ("completed or aborted (an aborted run is rerun; only completed rows are analysed)", None),
    "note": ("why a run was aborted, or empty", None),
    "device": ("master device of the round (pointer, sim, forcedimension, ...)", None),
    "started_utc": ("round start (ISO 8601, UTC)", None),
    "wall_duration_s": ("wall-clock time from the round's start to its last answer", "s"),
    "method": ("mmt, mdt (shift over the estimated round trip, the paper's) or mdt-dt", None),
    "delay_s": ("round-trip delay Td (split equally between the directions)", "s"),
    "limit_m": ("MDT shift limit x_limit (0: MMT)", "m"),
    "velocity_m_per_s": ("A: target exploration velocity shown by the reference ball", "m/s"),
    "seed": ("seed of the round (simulated world; liver draws)", None),
    "subject_seed": ("seed of the simulated operator's traits (dry run: --device sim)", None),
    "rating": ("A: naturalness compared with the reference, 1-5: " + "; ".join(f"{k} {v}" for k, v in
               RATING_LABELS.items()), None),
    "rating_rt_s": ("A: time from the rating page's display to the answer", "s"),
    "answer_rt_s": ("B: time from the stiffness page's display to the answer", "s"),
    "answer_errors": ("B: areas whose named stiffness differs from the true one (0-3)", None),
    "s1": ("B: S1 '" + S1 + "' 1 strongly disagree .. 5 strongly agree", None),
    "s2": ("B: S2 '" + S2 + "' 1 strongly disagree .. 5 strongly agree", None),
    "likert_rt_s": ("B: time from the questionnaire's display to the answer", "s"),
    "force_errors": ("touched areas whose peak master force exceeded 4 N", None),
    "max_contact_force_n": ("peak slave-environment contact force of the round", "N"),
    "stiffness_errors": ("B: stiffness identification errors: the participant's answers against the truth (0-3)", None),
    "force_error": ("the round's peak master force exceeded 4 N", None),
    "time_error": ("the round took longer than 15 s", None),
}


def _describe(col: str) -> dict[str, str]:
    if col in _DESCRIPTIONS:
        d, u = _DESCRIPTIONS[col]
    elif col.startswith("packets_"):
        d, u = f"packet count ({col[8:].replace('_', ' ')})", None
    elif col.startswith("answer_area"):
        d, u = f"B: stiffness the participant named for area {col[11]} (soft 100, medium 500, hard 2500)", "N/m"
    elif col.startswith("stiffness_area"):
        d, u = f"B: true stiffness of area {col[14]}", "N/m"
    elif col.startswith("k_init_area"):
        d, u = f"B: prior stiffness rendered at area {col[11]} before a measurement (MMT)", "N/m"
    else:
        d = f"metric {col} of the simulated experiments' trials.parquet (SPEC §6)"
        u = next((unit for suffix, unit in (("_n_per_m", "N/m"), ("_n_per_s", "N/s"), ("_s", "s"), ("_m", "m"),
                                            ("_n", "N"), ("_j", "J")) if col.endswith(suffix)), None)
    out = {"Description": d}
    if u:
        out["Units"] = u
    return out


def beh_sidecar(experiment: str) -> dict[str, Any]:
    cols = beh_columns(experiment)
    side = {c: _describe(c) for c in cols}
    side["status"]["Levels"] = {"completed": "round and its questions done", "aborted": "cut off; run again"}
    return side


def pref_sidecar() -> dict[str, Any]:
    return {
        "participant_id": {"Description": "pseudonymous participant label"},
        "task": {"Description": "experiment (b)"},
        "session": {"Description": "main session (0-based)"},
        "pass": {"Description": "pass over the delays (0 or 1)"},
        "delay_s": {"Description": "round-trip delay of the session", "Units": "s"},
        "preferred_index": {"Description": "plan index of the round the participant preferred (naturalness and comfort)"},
        "preferred_method": {"Description": "method of the preferred round", "Levels": {"mmt": "MMT", "mdt": "MDT"}},
        "other_method": {"Description": "method of the session's other round"},
        "preferred_rt_s": {"Description": "time from the question's display to the answer", "Units": "s"},
        "note": {"Description": "empty, or why the answer is missing"},
    }


# ---------------------------------------------------------------- views


def _choice(name: str, labels: Mapping[Any, str], prompt: str | None = None) -> dict:
    b = {"kind": "choice", "name": name, "options": [{"value": v, "label": f"{v} - {t}" if isinstance(v, int) else t}
                                                     for v, t in labels.items()]}
    if prompt:
        b["label"] = prompt
    return b


def _text(t: str) -> dict:
    return {"kind": "text", "text": t}


def instructions_view(experiment: str, resumed: bool) -> dict:
    if experiment == "a":
        blocks = [
            _text("You move a ball (the tool) with the device and touch a flat surface several times. The picture is "
                  "the remote camera: it reaches you with the network's delay. With the mouse: drag in the picture, "
                  "or hold the arrow keys \u2193 and \u2191 (they move at the speed to follow)."),
            _text("An orange ball moves at the speed to follow; your measured speed is shown as a number. Move at "
                  "that speed, touch the surface, press briefly, and move back up."),
            _text("First you feel a round without delay: the reference. After each further round, rate how natural "
                  "touching felt compared with it, from 1 (completely distorted) to 5 (no difference)."),
        ]
    else:
        blocks = [
            _text("The object has three areas side by side. Touch each area once, from left to right, and decide "
                  "whether it is soft, medium or hard. With the mouse: drag in the picture, or hold the arrow keys "
                  "(\u2193 \u2191 down and up, \u2190 \u2192 to the next area)."),
            _text(f"Keep the force below {FORCE_LIMIT_N:g} N (the bar turns red above it) and finish within "
                  f"{TIME_LIMIT_S:g} s. Too much force, too much time and a wrong stiffness are errors; the page "
                  "shows them as they happen."),
            _text("After each round you name the areas' stiffness and answer two statements; after every two rounds "
                  "you say which of the two you preferred. Two training rounds come first."),
        ]
    if resumed:
        blocks.insert(0, _text("Welcome back: the study continues where it stopped."))
    return {"id": f"instructions-{experiment}", "title": "Instructions", "blocks": blocks, "submit": "Start"}


def reference_view() -> dict:
    return {"id": "reference", "title": "Reference round (no delay)",
            "blocks": [_text("This round has no delay. Remember how touching the surface feels: you will compare "
                             "every later round with it.")], "submit": "Begin"}


def training_view(i: int, n: int) -> dict:
    return {"id": f"training-{i}", "title": f"Training round {i + 1} of {n}",
            "blocks": [_text("Touch the three areas, keep the force under the line and be quick. After the round "
                             "you will see the correct stiffnesses.")], "submit": "Begin"}


def session_view(s: int, n: int, first: bool) -> dict:
    blocks = [] if first else [_text("Take a short break. Continue when you are ready.")]
    blocks.append(_text(f"Session {s + 1} of {n} begins. Each round starts by itself when the picture is ready; "
                        "the questions follow each round."))
    return {"id": f"session-{s}", "title": "Break" if not first else f"Session {s + 1} of {n}", "blocks": blocks,
            "submit": "Continue"}


def round_view(entry: dict, n_in_session: int) -> dict:
    """Shown during a round (no submit: the round ends by itself)."""
    if entry["phase"] != "main":
        title = "Reference round" if entry["phase"] == "reference" else "Training round"
    else:
        title = f"Round {entry['round'] + 1} of {n_in_session}"
    return {"id": f"round-{entry['index']}", "title": title, "blocks": [], "submit": None}


def rating_view(entry: dict) -> dict:
    return {"id": f"rating-{entry['index']}", "title": "How natural was it?",
            "blocks": [_text("Compared with the reference round, touching the surface felt:"),
                       _choice("rating", RATING_LABELS)], "submit": "Next"}


def stiffness_view(entry: dict) -> dict:
    names = ("left", "middle", "right")
    labels = {str(int(k)): v for k, v in STIFFNESS_LABELS.items()}
    return {"id": f"stiffness-{entry['index']}", "title": "Stiffness of the areas",
            "blocks": [_text("How stiff was each area?")] + [_choice(f"area{i}", labels, f"{names[i]} area")
                                                            for i in range(N_LIVER_AREAS)], "submit": "Next"}


def feedback_view(entry: dict, answers: dict) -> dict:
    names = ("left", "middle", "right")
    lines = []
    for i in range(N_LIVER_AREAS):
        true = STIFFNESS_LABELS[float(entry[f"stiffness_area{i}_n_per_m"])]
        said = STIFFNESS_LABELS[float(answers[f"area{i}"])]
        lines.append(_text(f"{names[i]} area: {true}" + ("" if true == said else f" (you said {said})")))
    return {"id": f"feedback-{entry['index']}", "title": "The correct stiffnesses", "blocks": lines, "submit": "Next"}


def likert_view(entry: dict) -> dict:
    return {"id": f"likert-{entry['index']}", "title": "About this round",
            "blocks": [_choice("s1", LIKERT_LABELS, "S1: " + S1), _choice("s2", LIKERT_LABELS, "S2: " + S2)],
            "submit": "Next"}


def preference_view(s: int, first: dict, second: dict) -> dict:
    return {"id": f"preference-{s}", "title": "Which round did you prefer?",
            "blocks": [_text("Considering naturalness and comfort, which round of this session did you prefer?"),
                       _choice("preferred", {str(first["index"]): "the first round", str(second["index"]): "the second round"})],
            "submit": "Next"}


def end_view(experiment: str) -> dict:
    return {"id": "end", "title": "Thank you",
            "blocks": [_text("The study is complete. Thank you for taking part."),
                       _text(f"Anything you want to tell us (optional, at most {TEXT_MAX_CHARS} characters):"),
                       {"kind": "textarea", "name": "comment", "max_chars": TEXT_MAX_CHARS}], "submit": "Finish"}


# ---------------------------------------------------------------- the simulated participant


def answer_errors(entry: Mapping[str, Any], answers: Mapping[str, Any]) -> int:
    return sum(1 for i in range(N_LIVER_AREAS)
               if not math.isclose(float(answers[f"area{i}"]), float(entry[f"stiffness_area{i}_n_per_m"])))


def round_cost(row: Mapping[str, Any]) -> float:
    """Perceptual cost (threshold units) of a round's metrics (:func:`trial_costs`)."""
    import pandas as pd

    frame = pd.DataFrame([{k: row.get(k, math.nan) for k in ("asynchrony_s", "shift_at_contact_m", "model_jump_n",
                                                             "peak_master_force_n")}])
    return float(trial_costs(frame.astype(float))["cost"].iloc[0])


class SimParticipant:
    """The dry run's participant: rounds by the simulator with the simulated operator
    (:func:`~mdteleop.experiments.trial.run_condition`, faster than real time), answers from its
    perception: the rating from the perceptual cost (:func:`rating_from_cost`), the stiffness
    answers the operator identified, S1 agreeing (5) when the round had no error and disagreeing
    (2) otherwise, S2 = 6 − rating, the preferred round the one of lower cost (the first on a tie).
    """

    device = "sim"

    async def show(self, view: dict, context: dict) -> dict:
        vid = view["id"]
        row = context.get("row", {})
        if vid.startswith("rating-"):
            return {"rating": rating_from_cost(round_cost(row))}
        if vid.startswith("stiffness-"):
            out = {}
            for i in range(N_LIVER_AREAS):
                k = row.get(f"identified_area{i}_n_per_m", math.nan)
                if not (isinstance(k, float) and math.isfinite(k)):
                    k = B_STIFFNESSES_N_PER_M[0]  # never touched: the participant guesses "soft"
                out[f"area{i}"] = str(int(k))
            return out
        if vid.startswith("likert-"):
            ok = not (row.get("force_error") or row.get("time_error") or row.get("answer_errors"))
            return {"s1": 5 if ok else 2, "s2": 6 - rating_from_cost(round_cost(row))}
        if vid.startswith("preference-"):
            a, b = context["rows"]
            pick = a if round_cost(b) >= round_cost(a) - 1e-9 else b
            return {"preferred": str(pick["index"])}
        if vid == "end":
            return {"comment": ""}
        return {}

    async def run_round(self, entry: dict, sd: StudyDir, attempt: int) -> dict:
        from mdteleop.experiments.trial import run_condition

        cond = {k: v for k, v in entry.items() if k not in ("phase", "index", "delay_index", "pass")}
        path = sd.mcap_path(entry["index"], attempt, "sim")
        return await asyncio.to_thread(run_condition, cond, lambda res: write_sim_mcap(path, res, entry))

    async def close(self) -> None:
        return None


SIM_FIELDS = (("t_s", "R_T", 0), ("xm_x_m", "R_XM", 0), ("xm_y_m", "R_XM", 1), ("xm_z_m", "R_XM", 2),
              ("fm_x_n", "R_FM", 0), ("fm_y_n", "R_FM", 1), ("fm_z_n", "R_FM", 2), ("xs_z_m", "R_XS", 2),
              ("fe_z_n", "R_FE", 2), ("sigma_m", "R_SIGMA", 0), ("k_rendered_n_per_m", "R_K", 0),
              ("jump_n", "R_JUMP", 0), ("video_contact", "R_VCONTACT", 0), ("td_estimate_s", "R_DELAY", 0))


def write_sim_mcap(path, result, entry: dict) -> None:
    """The dry run's raw log of one round: the simulator's per-tick series (topic ``/sim/trace``,
    the fields of :data:`SIM_FIELDS`, SI), the round's condition and metrics."""
    from mdteleop.net import mcaplog
    from mdteleop.sim import runner

    cols = [getattr(runner, name) + off for _, name, off in SIM_FIELDS]
    with mcaplog.McapLogger(path, station="study-sim", metadata={"round": json.dumps(entry, default=str)}) as lg:
        ch = mcaplog.RecordChannel(lg, "/sim/trace", [f for f, _, _ in SIM_FIELDS], title="SimTrace",
                                   description="simulated round, one record per control tick (SI units)")
        rec = result.rec[:, cols]
        for row in rec:
            ch.write(row, log_time_ns=int(row[0] * 1e9))
        lg.write_metrics({k: v for k, v in result.metrics.items() if isinstance(v, (int, float, str, type(None)))})


# ---------------------------------------------------------------- the runner


def _now_utc() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


async def _ask(participant, view: dict, context: dict | None = None) -> tuple[dict, float]:
    t0 = time.monotonic()
    answers = await participant.show(view, context or {})
    return answers, time.monotonic() - t0


def _base_row(sd: StudyDir, entry: dict, attempt: int, device: str) -> dict:
    row = {"participant_id": sd.participant, "task": sd.experiment, "phase": entry["phase"], "index": entry["index"],
           "session": entry["session"], "pass": entry.get("pass", 0), "round": entry["round"], "attempt": attempt,
           "device": device}
    for c in condition_columns(sd.experiment):
        row[c] = entry.get(c)
    return row


def _recover(sd: StudyDir, beh: TsvAppender, plan: dict, device: str) -> tuple[set[int], dict[int, int]]:
    """Completed plan indices, and the next attempt number per index; rounds started but never
    finished (killed process, power loss) get their aborted row now."""
    rows = beh.rows()
    done = {int(r["index"]) for r in rows if r["status"] == "completed"}
    attempts: dict[int, int] = {}
    for r in rows:
        attempts[int(r["index"])] = max(attempts.get(int(r["index"]), 0), int(r["attempt"]))
    by_index = {e["index"]: e for e in plan["rounds"]}
    for ev in sd.journal_events():
        if ev.get("event") != "start":
            continue
        i, a = int(ev["index"]), int(ev["attempt"])
        if i in done or a <= attempts.get(i, 0):
            continue
        row = _base_row(sd, by_index[i], a, ev.get("device", device))
        row.update(status="aborted", note="interrupted: the study stopped before the round's questions were answered",
                   started_utc=ev.get("t_utc"))
        beh.append(row)
        attempts[i] = a
    return done, attempts


async def run_study(sd: StudyDir, plan: dict, participant, *, log=print) -> dict:
    """Run (or resume) ``plan`` with ``participant``; returns counts of what was done."""
    exp = sd.experiment
    beh = TsvAppender(sd.tsv_path, beh_columns(exp))
    side = sd.name("beh.json")
    if not side.exists():
        from .data import write_atomic
        write_atomic(side, json.dumps(beh_sidecar(exp), indent=1) + "\n")
    pref = None
    if exp == "b":
        pref = TsvAppender(sd.pref_path, PREF_COLUMNS)
        pside = sd.name("desc-preference_beh.json")
        if not pside.exists():
            from .data import write_atomic
            write_atomic(pside, json.dumps(pref_sidecar(), indent=1) + "\n")
    done, attempts = _recover(sd, beh, plan, participant.device)
    prefs_done = {int(r["session"]) for r in pref.rows()} if pref is not None else set()
    entries = plan["rounds"]
    if all(e["index"] in done for e in entries) and (exp == "a" or prefs_done >= {e["session"] for e in entries
                                                                                 if e["phase"] == "main"}):
        return {"ran": 0, "aborted": 0, "complete": True}
    counts = {"ran": 0, "aborted": 0, "complete": False}
    await _ask(participant, instructions_view(exp, bool(done)))
    sessions = sorted({e["session"] for e in entries if e["phase"] == "main"})
    by_session: dict[int, list[dict]] = {s: [e for e in entries if e["session"] == s] for s in sessions}
    completed_rows: dict[int, dict] = {}
    for r in beh.rows():
        if r["status"] == "completed":
            completed_rows[int(r["index"])] = r
    pre = [e for e in entries if e["phase"] != "main"]
    if exp == "a" and pre and pre[0]["index"] not in done:
        await _ask(participant, reference_view())
    for e in pre:
        if e["index"] in done:
            continue
        if exp == "b":
            await _ask(participant, training_view(e["round"], len(pre)))
        await _one_round(sd, beh, participant, e, len(pre), attempts, counts, log)
    for k, s in enumerate(sessions):
        block = by_session[s]
        todo = [e for e in block if e["index"] not in done]
        need_pref = exp == "b" and s not in prefs_done
        if not todo and not need_pref:
            continue
        if todo:
            await _ask(participant, session_view(k, len(sessions), first=k == 0))
        for e in todo:
            row = await _one_round(sd, beh, participant, e, len(block), attempts, counts, log)
            completed_rows[e["index"]] = row
        if need_pref and len(block) == 2:
            a, b = (completed_rows[block[0]["index"]], completed_rows[block[1]["index"]])
            ans, rt = await _ask(participant, preference_view(k, block[0], block[1]), {"rows": (a, b)})
            pi = int(ans["preferred"])
            chosen = next(e for e in block if e["index"] == pi)
            other = next(e for e in block if e["index"] != pi)
            pref.append({"participant_id": sd.participant, "task": exp, "session": s, "pass": block[0].get("pass", 0),
                         "delay_s": block[0]["delay_s"], "preferred_index": pi, "preferred_method": chosen["method"],
                         "other_method": other["method"], "preferred_rt_s": round(rt, 3), "note": ""})
    ans, _ = await _ask(participant, end_view(exp))
    if ans.get("comment"):
        sd.journal({"event": "comment", "text": str(ans["comment"])[:TEXT_MAX_CHARS]})
    sd.journal({"event": "end"})
    counts["complete"] = True
    return counts


def _row_value(v):
    if isinstance(v, str):
        try:
            return float(v)
        except ValueError:
            return v
    return v


async def _one_round(sd: StudyDir, beh: TsvAppender, participant, e: dict, n_in_session: int,
                     attempts: dict[int, int], counts: dict, log) -> dict:
    exp = sd.experiment
    mcols = metric_columns(exp)
    while True:
        attempt = attempts.get(e["index"], 0) + 1
        attempts[e["index"]] = attempt
        started = _now_utc()
        t0 = time.monotonic()
        sd.journal({"event": "start", "index": e["index"], "attempt": attempt, "device": participant.device})
        row = _base_row(sd, e, attempt, participant.device)
        row["started_utc"] = started
        try:
            metrics = await participant.run_round(e, sd, attempt)
            row.update({c: metrics.get(c) for c in mcols})
            if exp == "a":
                if e["phase"] == "main":
                    ans, rt = await _ask(participant, rating_view(e), {"row": row})
                    row.update(rating=int(ans["rating"]), rating_rt_s=round(rt, 3))
            else:
                ans, rt = await _ask(participant, stiffness_view(e), {"row": row})
                for i in range(N_LIVER_AREAS):
                    row[f"answer_area{i}_n_per_m"] = float(ans[f"area{i}"])
                row["answer_rt_s"] = round(rt, 3)
                row["answer_errors"] = answer_errors(e, ans)
                row["stiffness_errors"] = row["answer_errors"]  # the participant's identification is the result
                if e["phase"] == "training":
                    await _ask(participant, feedback_view(e, ans), {"row": row})
                else:
                    ans2, rt2 = await _ask(participant, likert_view(e), {"row": row})
                    row.update(s1=int(ans2["s1"]), s2=int(ans2["s2"]), likert_rt_s=round(rt2, 3))
        except RoundAborted as why:
            row.update(status="aborted", note=str(why)[:200], wall_duration_s=round(time.monotonic() - t0, 3))
            beh.append(row)
            counts["aborted"] += 1
            failed = counts.setdefault("failed_in_a_row", 0) + 1
            counts["failed_in_a_row"] = failed
            if failed >= MAX_ABORTS_IN_A_ROW:
                raise StudyStopped(f"round {e['index'] + 1} aborted {failed} times in a row ({why}); the study "
                                   "stopped: fix the cause, then continue with --resume") from None
            log(f"study: round {e['index'] + 1} aborted ({why}); running it again")
            continue
        counts["failed_in_a_row"] = 0
        row.update(status="completed", note="", wall_duration_s=round(time.monotonic() - t0, 3))
        beh.append(row)
        counts["ran"] += 1
        return {k: _row_value(v) if not isinstance(v, (int, float)) else v for k, v in row.items()}
