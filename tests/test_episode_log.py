"""The shared episode log: openpi's success accounting, settings-checked resumes, retried errors, the
annotated plot; and the client CLIs' shared parameter check and run record."""

import argparse
import json

import pytest

from cofact_client.cli_args import (
    DefaultsHelpFormatter,
    applied_defaults,
    check_params_against_metadata,
    recordable_run,
)
from cofact_sim.episode_log import (
    EpisodeLog,
    SettingsMismatch,
    all_errors,
    summarize,
    summary_figure,
    summary_table,
)


def rec(task_id, episode, status, condition="none", **extra):
    return {"condition": condition, "task_id": task_id, "episode": episode, "status": status,
            "success": status == "success", "task": f"task {task_id}", "steps": 10, **extra}


# ------------------------------------------------------------------ success as openpi counts it
def test_an_error_counts_as_a_failure_and_is_still_listed_apart():
    summary = summarize([rec(0, 0, "success"), rec(0, 1, "error"), rec(0, 2, "failure")])
    c = summary["conditions"]["none"]
    assert (c["episodes"], c["successes"], c["errors"]) == (3, 1, 1)
    assert c["success_rate"] == pytest.approx(1 / 3)  # not 1/2, which leaving the error out would give
    assert c["tasks"]["0"]["errors"] == 1 and c["tasks"]["0"]["success_rate"] == pytest.approx(1 / 3)


def test_the_average_is_total_successes_over_total_episodes_and_per_task_rates_stay():
    # task 0: 1 of 1; task 1: 1 of 4. Mean of task rates: 62.5%; openpi's total: 2 of 5 = 40%.
    records = [rec(0, 0, "success")] + [rec(1, e, s) for e, s in enumerate(["success", "failure", "failure", "error"])]
    c = summarize(records)["conditions"]["none"]
    assert c["success_rate"] == pytest.approx(0.4)
    assert c["tasks"]["0"]["success_rate"] == 1.0 and c["tasks"]["1"]["success_rate"] == 0.25
    lo, hi = c["success_ci95"]
    assert 0 < lo < 0.4 < hi < 1
    table = summary_table(summarize(records))
    assert "100.0%" in table and "25.0%" in table and "40.0%" in table and "2/5" in table


def test_all_errors_means_nothing_was_evaluated():
    assert all_errors([rec(0, 0, "error"), rec(0, 1, "error")])
    assert not all_errors([rec(0, 0, "error"), rec(0, 1, "failure")])
    assert not all_errors([])


# ------------------------------------------------------------------ resumes
def test_a_resume_with_other_settings_is_refused_naming_them(tmp_path):
    settings = {"checkpoint": "/ckpt/a", "mode": "opg", "gamma": 2.0, "beta": 0.15, "max_steps": 300, "seed": 7}
    log = EpisodeLog(tmp_path, settings)
    log.append(rec(0, 0, "success"))
    assert EpisodeLog(tmp_path, dict(settings)).done() == {("none", 0, 0)}  # the same settings resume
    with pytest.raises(SettingsMismatch, match=r"max_steps=300 \(now 15\), mode='opg' \(now 'none'\)"):
        EpisodeLog(tmp_path, {**settings, "mode": "none", "max_steps": 15})
    with pytest.raises(SettingsMismatch, match="checkpoint"):
        EpisodeLog(tmp_path, {**settings, "checkpoint": "/ckpt/b"})


def test_a_log_without_recorded_settings_is_not_resumed_blindly(tmp_path):
    EpisodeLog(tmp_path).append(rec(0, 0, "success"))
    with pytest.raises(SettingsMismatch, match="without recorded settings"):
        EpisodeLog(tmp_path, {"mode": "opg"})


def test_retry_errors_runs_errored_episodes_again_and_the_latest_record_counts(tmp_path):
    log = EpisodeLog(tmp_path, {"mode": "opg"})
    log.append(rec(0, 0, "success"))
    log.append(rec(0, 1, "error", error="ServerUnavailable"))
    assert log.done() == {("none", 0, 0), ("none", 0, 1)}
    assert log.done(retry_errors=True) == {("none", 0, 0)}
    log.append(rec(0, 1, "failure"))
    latest = log.latest([("none", 0, 0), ("none", 0, 1)])
    assert [r["status"] for r in latest] == ["success", "failure"]
    assert log.done(retry_errors=True) == {("none", 0, 0), ("none", 0, 1)}
    assert summarize(latest)["conditions"]["none"]["errors"] == 0


# ------------------------------------------------------------------ the plot
def test_a_zero_percent_plot_says_so_with_counts_intervals_mode_and_checkpoint():
    records = [rec(0, e, "failure", mode="none", gamma=0.0, beta=0.0) for e in range(2)] + \
              [rec(1, 0, "error", mode="none", gamma=0.0, beta=0.0)]
    summary = {**summarize(records), "parameters": "mode none, gamma 0, beta 0", "checkpoint": "/x/checkpoints/tiny"}
    fig = summary_figure(summary, "LIBERO-goal")
    ax = fig.axes[0]
    assert {"0/2", "0/1"} <= {t.get_text() for t in ax.texts}
    assert "mode none" in ax.get_title() and "tiny" in ax.get_title()
    (label,) = [t.get_text() for t in ax.get_legend().get_texts()]
    assert "0.0% (0/3, 95% CI 0-" in label


# ------------------------------------------------------------------ the shared CLI helpers
META = {"modes": ["none", "opg", "cfg", "add", "sub"], "defaults": {"mode": "opg", "gamma": 2.0, "beta": 0.15}}


def test_parameters_are_checked_against_the_servers_metadata():
    assert check_params_against_metadata({"mode": "opg", "gamma": 1.0, "beta": 0.0}, META) is None
    assert "not a mode this server has; expected one of none, ccr, opg" in check_params_against_metadata(
        {"mode": "opgg"}, META)
    assert "finite number >= 0" in check_params_against_metadata({"gamma": float("nan")}, META)
    assert "finite number >= 0" in check_params_against_metadata({"beta": -0.1}, META)
    ranged = {**META, "parameter_ranges": {"gamma": [0, 20], "beta": [0, 1]}}
    assert "outside this server's range [0, 1]" in check_params_against_metadata({"beta": 1.5}, ranged)
    assert applied_defaults({"gamma": 1.0}, META) == {"mode": "opg", "gamma": 1.0, "beta": 0.15}


def test_the_run_record_never_holds_the_api_key():
    p = argparse.ArgumentParser()
    p.add_argument("--api-key")
    p.add_argument("--mode")
    argv = ["--api-key", "s3cret", "--mode", "opg"]
    record = recordable_run(p.parse_args(argv), argv + ["--api-key=s3cret"])
    assert "s3cret" not in json.dumps(record)
    assert record["config"] == {"mode": "opg"} and record["argv"][:2] == ["--api-key", "***"]


def test_help_shows_defaults_where_there_are_some():
    p = argparse.ArgumentParser(formatter_class=DefaultsHelpFormatter)
    p.add_argument("--seed", type=int, default=7, help="seed")
    p.add_argument("--mode", default=None, help="mode")
    p.add_argument("--ray", action="store_true", help="ray")
    text = p.format_help()
    assert "seed (default: 7)" in text and "mode (default" not in text and "ray (default" not in text


def test_a_torn_last_line_is_cut_on_resume_and_the_next_record_is_kept(tmp_path):
    import subprocess
    import sys

    # a writer killed mid-record: one whole record, then half of the next
    whole, torn = json.dumps(rec(0, 0, "failure")), json.dumps(rec(0, 1, "failure"))[:7]
    code = (f"import os, sys; f = open(sys.argv[1], 'w'); f.write({whole!r} + '\\n'); "
            f"f.write({torn!r}); f.flush(); os._exit(9)")
    (tmp_path / "episodes.jsonl").touch()
    subprocess.run([sys.executable, "-c", code, str(tmp_path / "episodes.jsonl")], timeout=60)
    log = EpisodeLog(tmp_path)
    log.append(rec(0, 1, "success"))
    records = EpisodeLog(tmp_path).records()
    assert records[0] == rec(0, 0, "failure") and records[1]["status"] == "success" and len(records) == 2


@pytest.mark.parametrize("line", ["{}", '{"condition": "none", "task_id": 0}', "[1, 2]", "7", "null",
                                  json.dumps(rec(0, 1, "maybe")), json.dumps({**rec(0, 1, "success"), "episode": [1]})])
def test_a_valid_but_incomplete_last_record_is_treated_like_a_torn_line(tmp_path, line):
    """A last line that is JSON but not a whole record (`{}`) is skipped as a torn one is: that episode runs again,
    and reading the log (done, latest, the summary) raises nothing."""
    (tmp_path / "episodes.jsonl").write_text(json.dumps(rec(0, 0, "success")) + "\n" + line + "\n")
    log = EpisodeLog(tmp_path)
    assert log.done() == {("none", 0, 0)}
    assert log.latest() == [rec(0, 0, "success")]
    log.append(rec(0, 1, "failure"))
    assert summarize(EpisodeLog(tmp_path).latest())["conditions"]["none"]["episodes"] == 2


def test_the_applied_parameters_leave_out_episodes_that_errored_before_any_reply():
    """An episode that errored before the server answered records the requested mode but no gamma or beta."""
    from cofact_sim.episode_log import applied_parameters

    answered = {**rec(0, 0, "success"), "mode": "none", "gamma": 2.0, "beta": 0.15}
    unanswered = {**rec(0, 1, "error"), "mode": "none", "gamma": None, "beta": None}
    assert applied_parameters([answered, unanswered]) == "ccr (gamma 2, beta 0.15): mode none, gamma 2, beta 0.15"
    assert applied_parameters([unanswered]) == "parameters unknown"
