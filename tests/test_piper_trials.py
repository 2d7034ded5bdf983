"""The trial protocol's bookkeeping and report, without an arm or a server: the seeded balanced order,
the session directory (refusal of other settings, a torn last line, aborted trials run again), the
operator's labels on a text stream, and the statistics of the report."""

import io
import json
from collections import Counter

import pytest

from cofact_piper.trial_report import summarize, write_report
from cofact_piper.trials import Operator, Session, SessionError, mode_params, remaining, trial_plan


def test_the_order_is_balanced_abba_seeded_and_pairs_share_a_setup():
    plan = trial_plan(["IV", "II"], ["standard", "ood"], ["none", "opg+ccr"], trials=6, seed=3)
    assert len(plan) == 2 * 2 * 2 * 6 and [t["index"] for t in plan] == list(range(48))
    assert set(Counter((t["task"], t["condition"], t["mode"]) for t in plan).values()) == {6}
    block = [(t["condition"], t["mode"]) for t in plan[:8]]
    assert block[4:] == block[:4][::-1]  # A B C D | D C B A: a linear drift hits every arm alike
    assert plan == trial_plan(["IV", "II"], ["standard", "ood"], ["none", "opg+ccr"], trials=6, seed=3)
    assert plan != trial_plan(["IV", "II"], ["standard", "ood"], ["none", "opg+ccr"], trials=6, seed=4)
    pairs = Counter(t["pair"] for t in plan)
    assert set(pairs.values()) == {2}  # each set-up: one trial per mode
    for pair in pairs:
        members = [t for t in plan if t["pair"] == pair]
        assert len({t["condition"] for t in members}) == 1 and {t["mode"] for t in members} == {"none", "opg+ccr"}


def test_an_odd_trial_count_ends_with_a_half_block():
    plan = trial_plan(["IV"], ["standard"], ["none", "opg+ccr"], trials=3, seed=0)
    assert Counter(t["mode"] for t in plan) == {"none": 3, "opg+ccr": 3}


def test_modes_become_cofact_parameters():
    assert mode_params("none", None, None) == {"mode": "none", "beta": 0.0, "gamma": 0.0}
    assert mode_params("none", 0.2, 3.0) == {"mode": "none", "beta": 0.0, "gamma": 0.0}  # plain whatever the flags
    assert mode_params("opg+ccr", 0.2, 3.0) == {"mode": "opg", "beta": 0.2, "gamma": 3.0}
    assert mode_params("opg+ccr", None, None) == {"mode": "opg", "gamma": 2.0, "beta": 0.15}  # pinned, not the server's
    assert mode_params("opg", 0.2, None) == {"mode": "opg", "gamma": 2.0, "beta": 0.0}
    with pytest.raises(ValueError, match="--modes: 'opg\\+xyz' is not an intervention; expected one of none, ccr"):
        mode_params("opg+xyz", None, None)


def test_a_mode_run_at_other_parameters_is_a_row_of_its_own():
    """Two parameter sets are never one row: trials of opg+ccr the server ran at beta 0.1 are not pooled with those
    it ran at 0.15."""
    plan = trial_plan(["IV"], ["standard"], ["none", "opg+ccr"], trials=4, seed=0)
    pinned = {"none": mode_params("none", None, None), "opg+ccr": mode_params("opg+ccr", None, None)}
    records = []
    for i, t in enumerate(plan):
        applied = dict(pinned[t["mode"]])
        if t["mode"] == "opg+ccr" and i >= 4:
            applied["beta"] = 0.1
        records.append({**record(t), "cofact": pinned[t["mode"]], "applied": applied})
    cells = {c["mode"]: c for c in summarize(plan, records, ["none", "opg+ccr"])["cells"]}
    assert set(cells) == {"none", "opg+ccr", "opg+ccr: opg+ccr (gamma 2, beta 0.1)"}
    assert cells["opg+ccr"]["trials"] + cells["opg+ccr: opg+ccr (gamma 2, beta 0.1)"]["trials"] == 4
    assert cells["opg+ccr"]["parameters"]["beta"] == 0.15


def record(t, status="done", success=True):
    return {**t, "status": status, "success": success if status == "done" else None, "note": ""}


def test_a_session_resumes_refuses_other_settings_and_drops_a_torn_line(tmp_path):
    plan = trial_plan(["IV"], ["standard"], ["none", "opg+ccr"], trials=2, seed=0)
    session = Session(tmp_path, {"modes": ["none", "opg+ccr"], "trials": 2})
    assert session.open(plan) == []
    session.append(record(plan[0]))
    session.append(record(plan[1], status="aborted"))
    with session.records_file.open("a") as f:
        f.write('{"index": 2, "stat')  # a crash mid-write
    again = Session(tmp_path, {"modes": ["none", "opg+ccr"], "trials": 2})
    records = again.open(plan)
    assert [r["index"] for r in records] == [0, 1]
    assert session.records_file.read_text().endswith("}\n")  # the fragment is gone: the next append is whole
    assert [t["index"] for t in remaining(plan, records)] == [1, 2, 3]  # the aborted trial runs again
    with pytest.raises(SessionError, match="other settings .*trials: 2 there, 4 now"):
        Session(tmp_path, {"modes": ["none", "opg+ccr"], "trials": 4}).open(plan)


def test_the_operator_is_asked_again_until_the_answer_is_y_or_n():
    out = io.StringIO()
    op = Operator(io.StringIO("\nmaybe\nY the cube is in\ns\nno\n"), out)
    assert op.line("ready?") == ""
    assert op.label() == (True, "the cube is in")
    assert "'maybe' is not y or n" in out.getvalue()
    assert op.stop_pressed() and not op.stop_pressed()
    assert op.label() == (False, "")
    assert op.label() is None  # the stream closed


def test_the_report_counts_done_trials_with_wilson_intervals_and_pairs_modes(tmp_path):
    plan = trial_plan(["IV"], ["standard"], ["none", "opg+ccr"], trials=10, seed=0)
    wins = {"none": {0, 1, 2}, "opg+ccr": set(range(9))}  # per mode: which of its trials succeed
    seen = Counter()
    records = []
    for t in plan:
        i = seen[t["mode"]]
        seen[t["mode"]] += 1
        records.append(record(t, success=i in wins[t["mode"]]))
    records.append(record(plan[0], status="aborted"))  # the last record of a trial decides
    records[0] = record(plan[0], success=True)
    summary = write_report(tmp_path, plan, records, ["none", "opg+ccr"], "test")
    cells = {c["mode"]: c for c in summary["cells"]}
    assert cells["none"]["trials"] == 9 and cells["none"]["aborted"] == 1
    assert cells["opg+ccr"]["successes"] == 9 and cells["opg+ccr"]["trials"] == 10
    lo, hi = cells["opg+ccr"]["wilson95"]
    assert lo == pytest.approx(0.596, abs=1e-3) and hi == pytest.approx(0.982, abs=1e-3)  # Wilson, 9/10
    (paired,) = summary["paired"]
    assert paired["pairs"] == 9 and paired["difference"] > 0.5 and paired["mcnemar_p"] < 0.05
    assert (tmp_path / "report.png").stat().st_size > 10_000
    assert json.loads((tmp_path / "report.json").read_text())["trials_aborted"] == 1
    assert summarize(plan, [], ["none", "opg+ccr"])["trials_done"] == 0
