"""`cofact-client piper trials` against the real server (tiny checkpoint) and the real piper-sdk talking to
a fake arm on python-can's virtual bus, with a scripted operator on standard input."""

import argparse
import io
import json
import os
import signal
import threading
import time
import uuid

import numpy as np
import pytest

from cofact_piper.fake_piper import FakePiper

pytestmark = pytest.mark.slow


def trials_args(server, channel, out, *extra):
    p = argparse.ArgumentParser()
    sub = p.add_subparsers()
    from cofact_piper.trials_cli import add_trials_parser

    add_trials_parser(sub)
    return p.parse_args(["trials", "--task", "IV", "--trials", "1", "--modes", "none,opg+ccr", "--port",
                         str(server.port), "--can", channel, "--virtual-can", "--fake-cameras", "--no-home",
                         "--out", str(out), *extra])


def interrupt_once_running(steps_file, timeout_s=120):
    """Ctrl-C once the trial has executed a few actions."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if steps_file.exists() and len(steps_file.read_text().splitlines()) >= 3:
            break
        time.sleep(0.1)
    os.kill(os.getpid(), signal.SIGINT)


def test_ctrl_c_mid_trial_holds_records_it_aborted_and_a_rerun_resumes(server, tmp_path, monkeypatch, capsys):
    channel = f"vcan-{uuid.uuid4().hex[:8]}"
    out = tmp_path / "session"
    with FakePiper(channel) as fake:
        monkeypatch.setattr("sys.stdin", io.StringIO("\n"))  # ready; then Ctrl-C mid-trial
        timer = threading.Thread(target=interrupt_once_running, args=(out / "trials" / "000" / "steps.jsonl",))
        timer.start()
        args = trials_args(server, channel, out, "--max-steps", "600")
        code = args.run(args)
        timer.join()
        time.sleep(0.1)
        err = capsys.readouterr().err
        assert code == 2 and "trial #0 aborted (Ctrl-C)" in err and "runs again" in err
        np.testing.assert_allclose(fake.joint_targets[-1][1], fake.joints, atol=0.02)  # the arm holds
        assert fake.disable_count == 0 and not fake.estopped
        (aborted,) = [json.loads(line) for line in (out / "trials.jsonl").read_text().splitlines()]
        assert aborted["status"] == "aborted" and aborted["success"] is None and 0 < aborted["steps"] < 600

        # each trial: ready, then the operator's stop (s) at once, then the label
        monkeypatch.setattr("sys.stdin", io.StringIO("\ns\nperhaps\ny\n\ns\nn slipped\n"))
        args = trials_args(server, channel, out, "--max-steps", "600")
        code = args.run(args)
    assert code == 0
    records = [json.loads(line) for line in (out / "trials.jsonl").read_text().splitlines()]
    assert [(r["index"], r["status"]) for r in records] == [(0, "aborted"), (0, "done"), (1, "done")]
    assert [r["success"] for r in records[1:]] == [True, False] and records[2]["note"] == "slipped"
    assert all(r["stopped_by"] == "operator" and r["steps"] < 600 for r in records[1:])
    assert {r["mode"] for r in records[1:]} == {"none", "opg+ccr"}
    summary = json.loads((out / "report.json").read_text())
    assert summary["trials_done"] == 2 and summary["trials_aborted"] == 0 and summary["paired"][0]["pairs"] == 1
    assert (out / "trials" / "000" / "top.mp4").stat().st_size > 0 and (out / "report.png").exists()
    assert "'perhaps' is not y or n" in capsys.readouterr().out

    args = trials_args(server, channel, out, "--max-steps", "300")
    assert args.run(args) == 2
    assert capsys.readouterr().err.strip().endswith("(max_steps: 600 there, 300 now); use another --out")


def operator_stopping_after_an_action(out, labels, then=()):
    """Standard input of an operator who starts each trial, stops it (s) once it has executed an action (so a reply
    has come), labels it, then types `then`."""
    def lines():
        for label in labels:
            before = sum(len(f.read_text().splitlines()) for f in (out / "trials").glob("*/steps.jsonl"))
            yield "\n"
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline and sum(
                    len(f.read_text().splitlines()) for f in (out / "trials").glob("*/steps.jsonl")) <= before:
                time.sleep(0.05)
            yield "s\n"
            yield label + "\n"
        yield from (t + "\n" for t in then)
    return lines()


def test_each_mode_sends_and_records_its_parameters_the_operator_sees_no_figure_until_the_end(tmp_path, monkeypatch,
                                                                                            capsys):
    """Against a server whose defaults are gamma 0 and beta 0: opg+ccr still runs OPG at 2 with CCR at 0.15 (it once
    sent only {"mode": "opg"}, and the server's beta 0 dropped CCR unrecorded); each trial records what it sent and
    what the server applied. `q` pauses without a per-mode figure (the block order would tell the modes left); the
    finished session prints its report; --report-only needs only --out."""
    from conftest import start_server

    server = start_server(tmp_path, "--gamma", "0", "--beta", "0")
    channel = f"vcan-{uuid.uuid4().hex[:8]}"
    out = tmp_path / "session"
    try:
        with FakePiper(channel):
            monkeypatch.setattr("sys.stdin", operator_stopping_after_an_action(out, ["y"], ["q"]))  # then pause
            args = trials_args(server, channel, out, "--max-steps", "600")
            assert args.run(args) == 0
            paused = capsys.readouterr().out
            assert "1 of 2 trials done" in paused and "--report-only" in paused
            assert "%" not in paused and "paired" not in paused and not (out / "report.json").exists()
            monkeypatch.setattr("sys.stdin", operator_stopping_after_an_action(out, ["n"]))
            args = trials_args(server, channel, out, "--max-steps", "600")
            assert args.run(args) == 0
            finished = capsys.readouterr().out
    finally:
        server.stop()
    records = {r["mode"]: r for r in map(json.loads, (out / "trials.jsonl").read_text().splitlines())}
    sent = {"none": {"mode": "none", "gamma": 0.0, "beta": 0.0}, "opg+ccr": {"mode": "opg", "gamma": 2.0, "beta": 0.15}}
    for mode, params in sent.items():
        assert records[mode]["cofact"] == params and records[mode]["applied"] == params
    assert "paired" in finished and "mode opg, gamma 2, beta 0.15" in finished
    cells = {c["mode"]: c for c in json.loads((out / "report.json").read_text())["cells"]}
    assert set(cells) == {"none", "opg+ccr"} and cells["opg+ccr"]["parameters"] == sent["opg+ccr"]
    assert json.loads((out / "plan.json").read_text())["settings"]["interventions"] == sent

    (out / "report.json").unlink()
    p = argparse.ArgumentParser()
    from cofact_piper.trials_cli import add_trials_parser

    add_trials_parser(p.add_subparsers())
    args = p.parse_args(["trials", "--out", str(out), "--report-only"])  # no --task, --max-steps, ... repeated
    assert args.run(args) == 0
    assert "opg+ccr" in capsys.readouterr().out and (out / "report.json").exists()
    args = p.parse_args(["trials", "--out", str(tmp_path / "nothing"), "--report-only"])
    assert args.run(args) == 2
    assert capsys.readouterr().err.strip() == (f"cofact-client piper trials: {tmp_path / 'nothing'}: no trial session "
                                               "here (no plan.json); pass the --out of a session")
