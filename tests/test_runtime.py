"""The client runtime: the chunk broker (replan every k, a simulated inference delay, what RTC would be
handed, the real-time splice), the episode loop and its pacing, and subcommands found through entry
points without importing a simulator."""

import subprocess
import sys
import threading

import numpy as np
import pytest

from cofact_client.runtime import (
    ChunkBroker,
    ChunkExhaustedError,
    Environment,
    FixedRate,
    RealTimeChunkBroker,
    Runtime,
    Subscriber,
)


class ChunkServer:
    """A policy whose chunk n is [[n, 0], [n, 1], ...]: each action says which request and index it came from."""

    def __init__(self, horizon=10, metadata=None):
        self.horizon, self.calls, self.metadata = horizon, [], metadata or {}
        self.gate: threading.Event | None = None  # set: the reply may go out
        self.fail_next = False

    def infer(self, obs, **kwargs):
        n = len(self.calls)
        self.calls.append({"obs": obs, **kwargs})
        if self.gate is not None:
            assert self.gate.wait(5)
            self.gate.clear()
        if self.fail_next:
            self.fail_next = False
            raise ConnectionError("server gone")
        return {"actions": np.array([[n, i] for i in range(self.horizon)], np.float32), "cofact": {"mode": "opg"}}


def answered(broker, steps):
    return [tuple(int(v) for v in broker.infer({"step": t})["actions"]) for t in range(steps)]


# ------------------------------------------------------------------ replan every k
def test_the_broker_executes_k_actions_of_each_chunk_then_asks_again():
    policy = ChunkServer()
    broker = ChunkBroker(policy, replan_steps=4, cofact={"mode": "none"}, request_kwargs=lambda step: {"seed": step})
    actions = answered(broker, 10)
    assert actions == [(0, 0), (0, 1), (0, 2), (0, 3), (1, 0), (1, 1), (1, 2), (1, 3), (2, 0), (2, 1)]
    assert [c["obs"]["step"] for c in policy.calls] == [0, 4, 8]  # each request carries that step's observation
    assert [(c["mode"], c["seed"]) for c in policy.calls] == [("none", 0), ("none", 4), ("none", 8)]
    assert broker.requests == broker.chunks == 3 and broker.last_reply["cofact"] == {"mode": "opg"}
    broker.reset()
    assert answered(broker, 1) == [(3, 0)]  # a new episode starts with a new chunk


def test_a_chunk_shorter_than_k_is_asked_again_when_it_runs_out():
    broker = ChunkBroker(ChunkServer(horizon=3), replan_steps=5)
    assert answered(broker, 4) == [(0, 0), (0, 1), (0, 2), (1, 0)]


# ------------------------------------------------------------------ a simulated inference delay
def test_a_simulated_delay_keeps_the_old_chunk_running_then_starts_the_new_one_at_action_d():
    policy = ChunkServer()
    broker = ChunkBroker(policy, replan_steps=4, delay_steps=2)
    actions = answered(broker, 14)
    # chunk 0 at once (nothing runs while the first is computed); asked again after 4 actions, at step 4;
    # 2 more of chunk 0 run meanwhile, then chunk 1 from its action 2; asked again at step 10
    assert actions == [(0, 0), (0, 1), (0, 2), (0, 3), (0, 4), (0, 5), (1, 2), (1, 3), (1, 4), (1, 5),
                       (1, 6), (1, 7), (2, 2), (2, 3)]
    assert [c["obs"]["step"] for c in policy.calls] == [0, 4, 10]


def test_the_rtc_inputs_are_the_unexecuted_actions_the_delay_and_the_horizon():
    policy = ChunkServer()
    broker = ChunkBroker(policy, replan_steps=4, delay_steps=2, send_rtc=True)
    answered(broker, 5)  # the second request goes out at step 4
    rtc = policy.calls[1]["rtc"]
    np.testing.assert_array_equal(rtc["prefix_actions"], [[0, i] for i in range(4, 10)])
    assert (rtc["delay"], rtc["horizon"]) == (2, 6) and rtc["prefix_actions"].dtype == np.float32
    assert "rtc" not in policy.calls[0]  # an episode's first request has no chunk to continue
    quiet = ChunkServer()
    broker = ChunkBroker(quiet, replan_steps=4, delay_steps=2)  # RTC off: kept, not sent
    answered(broker, 5)
    assert "rtc" not in quiet.calls[1] and broker.last_rtc.prefix_actions.shape == (6, 2)


def test_a_delay_the_chunks_cannot_cover_is_an_error_not_a_silent_hold():
    broker = ChunkBroker(ChunkServer(horizon=10), replan_steps=5, delay_steps=3)  # needs 5 + 2 x 3 = 11
    with pytest.raises(ChunkExhaustedError, match="replan_steps \\+ 2 x delay_steps"):
        answered(broker, 20)


# ------------------------------------------------------------------ the real-time broker
class FakeClock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def test_the_real_time_broker_splices_the_new_chunk_at_the_current_step():
    policy, clock = ChunkServer(), FakeClock()
    policy.gate = threading.Event()
    broker = RealTimeChunkBroker(policy, replan_steps=3, period_s=0.1, clock=clock)
    assert broker.infer({"step": 0})["actions"] is None  # waiting for the first chunk
    policy.gate.set()
    assert broker.wait_idle(5)
    clock.t += 0.1
    assert tuple(broker.infer({"step": 1})["actions"]) == (0, 1)  # one step has passed: action 0 is the past
    for t in (2, 3):
        clock.t += 0.1
        broker.infer({"step": t})
    assert len(policy.calls) == 1
    clock.t += 0.1
    assert tuple(broker.infer({"step": 4})["actions"]) == (0, 4)
    # three actions were executed: the next request went out from step 4's observation, chunk 0 keeps running
    assert len(policy.calls) == 2 and policy.calls[1]["obs"] == {"step": 4} and broker.busy
    np.testing.assert_array_equal(broker.last_rtc.prefix_actions, [[0, i] for i in range(4, 10)])
    ran = []
    for t in (5, 6):  # the reply takes three periods
        clock.t += 0.1
        ran.append(tuple(broker.infer({"step": t})["actions"]))
    assert ran == [(0, 5), (0, 6)]
    policy.gate.set()
    assert broker.wait_idle(5)
    clock.t += 0.1
    assert tuple(broker.infer({"step": 7})["actions"]) == (1, 3)  # observed at step 4, taken over at step 7
    assert broker.chunks == 2 and broker.delay_estimate == 3


def test_a_failed_request_drops_the_chunk_and_is_reported():
    policy, clock, errors = ChunkServer(), FakeClock(), []
    broker = RealTimeChunkBroker(policy, replan_steps=2, period_s=0.1, clock=clock, on_error=errors.append)
    broker.infer({})
    broker.wait_idle(5)
    policy.fail_next = True
    answers = []
    for _ in range(4):
        clock.t += 0.1
        answers.append(broker.infer({})["actions"])
        broker.wait_idle(5)
    # actions 1 and 2 of chunk 0; the failing request goes out with action 3; the next step holds and asks again
    assert [tuple(a) for a in answers[:3]] == [(0, 1), (0, 2), (0, 3)]
    assert answers[3] is None and broker.errors == 1 and isinstance(errors[0], ConnectionError)
    clock.t += 0.1
    assert tuple(broker.infer({})["actions"]) == (2, 1)  # the retry's chunk, one step after its observation


# ------------------------------------------------------------------ the episode loop
class Line(Environment):
    """A point on a line that succeeds at x >= goal; unobservable on the steps listed in `blind`."""

    def __init__(self, goal=5, blind=()):
        self.goal, self.blind, self.applied = goal, set(blind), []

    def reset(self):
        self.x, self.t = 0, -1

    def observation(self):
        self.t += 1
        return None if self.t in self.blind else {"x": self.x}

    def apply_action(self, action):
        self.applied.append(action)
        self.x += 0 if action is None else 1

    def done(self):
        return self.x >= self.goal

    def success(self):
        return self.x >= self.goal


class Always:
    def __init__(self, action):
        self.action, self.resets = action, 0

    def infer(self, obs):
        return {"actions": self.action}

    def reset(self):
        self.resets += 1


class Log(Subscriber):
    def __init__(self):
        self.events = []

    def on_episode_start(self):
        self.events.append("start")

    def on_step(self, step, observation, action):
        self.events.append((step, observation is None, action is None))

    def on_episode_end(self, result):
        self.events.append(("end", result.steps, result.success))


def test_the_loop_stops_when_the_environment_is_done_and_tells_its_subscribers():
    env, agent, log = Line(goal=3, blind={1}), Always(np.ones(1)), Log()
    result = Runtime(env, agent, max_steps=10, subscribers=[log]).run_episode()
    assert (result.steps, result.done, result.success, result.stopped) == (4, True, True, False)
    assert len(env.applied) == 3  # the unobservable step asked for no action and applied none
    assert log.events == ["start", (0, False, False), (1, True, True), (2, False, False), (3, False, False),
                          ("end", 4, True)]
    assert agent.resets == 1


def test_the_loop_ends_at_the_step_limit_or_on_a_stop_request():
    result = Runtime(Line(goal=99), Always(None), max_steps=6).run_episode()
    assert (result.steps, result.done, result.success) == (6, False, False)
    stop = threading.Event()
    stop.set()
    assert Runtime(Line(), Always(np.ones(1)), max_steps=6, stop=stop).run_episode().stopped


def test_fixed_rate_sleeps_out_each_period_and_counts_late_steps_without_catching_up():
    clock, slept = FakeClock(), []

    def sleep(dt):
        slept.append(round(dt, 6))
        clock.t += dt

    pace = FixedRate(10.0, clock, sleep)
    pace.start()
    clock.t += 0.03
    pace.wait()
    clock.t += 0.25  # a slow step
    pace.wait()
    clock.t += 0.01
    pace.wait()
    assert slept == [0.07, 0.09] and pace.missed == 1


# ------------------------------------------------------------------ subcommands through entry points
def test_the_top_level_help_imports_no_simulator_and_no_robot_package():
    code = ("import sys, cofact_client.cli as cli; parser = cli.build_parser(['--help']); text = parser.format_help(); "
            "assert all(n in text for n in ('libero', 'reach', 'piper')), text; "
            "bad = [m for m in sys.modules if m.split('.')[0] in "
            "('robosuite', 'libero', 'mujoco', 'cofact_sim', 'cofact_piper', 'piper_sdk', 'torch')]; "
            "assert not bad, bad; "
            "cli.build_parser(['reach', '--help']); assert 'cofact_sim.reach_env' in sys.modules; "
            "assert 'cofact_piper' not in sys.modules and 'robosuite' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True)
    done = subprocess.run([sys.executable, "-m", "cofact_client.cli", "--help"], capture_output=True, text=True)
    assert done.returncode == 0 and "reach" in done.stdout


def test_a_package_adds_a_subcommand_with_an_entry_point_alone(monkeypatch):
    from importlib.metadata import EntryPoint

    import cofact_client.cli as cli

    extra = EntryPoint("line", "test_runtime:add_line_subcommand", cli.GROUP)
    monkeypatch.setattr(cli, "entry_points", lambda group: [extra] if group == cli.GROUP else [])
    with pytest.raises(SystemExit) as exit_:
        cli.main(["line", "--steps", "3"])
    assert exit_.value.code == 3


def add_line_subcommand(subparsers):
    p = subparsers.add_parser("line", help="a point on a line")
    p.add_argument("--steps", type=int)
    p.set_defaults(run=lambda args: Runtime(Line(goal=99), Always(np.ones(1)), args.steps).run_episode().steps)
    return p


# ------------------------------------------------------------------ a new simulator: its environment class alone
from dataclasses import dataclass  # noqa: E402

from cofact_sim.simulator import EpisodeSpec, SimulatorEnvironment  # noqa: E402


@dataclass(frozen=True)
class GreyOptions:
    bar: float = 0.0


class GreyRoom(SimulatorEnvironment):
    """A simulator in a dozen lines: grey images, succeeds when the actions' first dims sum past a bar."""

    name, help, default_out, Options = "grey", "a grey room", "out/grey", GreyOptions

    @classmethod
    def add_arguments(cls, p):
        p.add_argument("--bar", type=float, default=0.0)

    @classmethod
    def prepare(cls, evaluation, meta):
        return {"bar": evaluation.options.bar}

    @classmethod
    def settings(cls, setup):
        return setup

    @classmethod
    def episodes(cls, evaluation, setup):
        return [EpisodeSpec("grey", 0, e) for e in range(evaluation.episodes)]

    max_steps, prompt = 7, "pick the red cube"

    def reset(self):
        self.total, self.steps = 0.0, 0

    def observation(self):
        size = self.meta.image_resolution[0]
        return {**{k: np.full((size, size, 3), 128, np.uint8) for k in self.meta.image_keys},
                self.meta.state_key: np.zeros(self.meta.state_dim, np.float32), self.meta.prompt_key: self.prompt}

    def apply_action(self, action):
        self.total += float(action[0])
        self.steps += 1

    def success(self):
        return self.total > self.setup["bar"]

    def record(self):
        return {"total": self.total}


def grey_room(argv):
    import argparse

    from cofact_sim.evaluation import add_subcommand

    parser = argparse.ArgumentParser()
    add_subcommand(parser.add_subparsers(), GreyRoom)
    args = parser.parse_args(["grey", *argv])
    return args.run(args)


class CrashingRoom(GreyRoom):
    """The grey room whose server crashes (SIGKILL, by the test) once the first episode is done."""

    name = "crashing"
    server = None  # the test's own cofact-serve

    def finish(self, record):
        super().finish(record)
        if self.spec.episode == 0:
            type(self).server.proc.kill()
            type(self).server.proc.wait()


@pytest.fixture
def crashing_run(tmp_path, launch_server, capsys):
    """Runs CrashingRoom with FLAGS against a fresh server that dies after episode 0: (exit code, seconds taken,
    stderr, the episode records in episode order)."""
    import argparse
    import json
    import time

    from cofact_sim.evaluation import add_subcommand

    def run(*flags: str, transport: str = "ws"):
        CrashingRoom.server = server = launch_server(tmp_path)
        parser = argparse.ArgumentParser()
        add_subcommand(parser.add_subparsers(), CrashingRoom)
        out = tmp_path / "crashing"
        args = parser.parse_args(["crashing", "--port", str(server.port if transport == "ws" else server.grpc_port),
                                  "--transport", transport, "--mode", "none", "--out", str(out), *flags])
        t0 = time.monotonic()
        try:
            code = args.run(args)
        finally:
            server.stop()
        elapsed = time.monotonic() - t0
        records = sorted((json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()),
                         key=lambda r: r["episode"])
        return code, elapsed, capsys.readouterr().err, records

    return run


@pytest.mark.slow
@pytest.mark.parametrize("transport", ["ws", "grpc"])
def test_a_run_where_episodes_errored_exits_1_says_how_many_and_waits_only_wait_s(transport, crashing_run):
    """The server dies after episode 0 of 3: the run exits 1 naming 2 of 3 errored episodes, and each of those
    waited about --wait-s (1 s) for the lost server, over gRPC too (not its 30 s receive timeout)."""
    code, elapsed, err, records = crashing_run("--wait-s", "1", "--episodes", "3", "--workers", "1",
                                               transport=transport)
    assert [r["status"] for r in records][1:] == ["error", "error"] and records[0]["status"] != "error", records
    errors = [r["error"] for r in records[1:]]
    assert elapsed < 20, f"{elapsed:.0f} s for 3 episodes with --wait-s 1; the errors: {errors}"
    assert all("ServerUnavailable" in e for e in errors), errors
    assert code == 1 and "2 of 3 episodes ended in an error" in err, (code, err)


@pytest.mark.slow
@pytest.mark.parametrize("workers", [1, 2])
def test_a_server_found_gone_is_waited_for_once_and_the_rest_are_errors(workers, crashing_run):
    """The server dies after episode 0 of 10 (--wait-s 3): the run waits for it once, records the 9 episodes left as
    errors (those after the first without trying the server) and exits 1; before, each episode waited --wait-s
    again (9 x 3 s)."""
    code, elapsed, err, records = crashing_run("--wait-s", "3", "--episodes", "10", "--workers", str(workers))
    errors = [r["error"] for r in records if r["status"] == "error"]
    assert len(records) == 10 and len(errors) >= 9 - workers, records
    assert elapsed < 3 * 4, f"{elapsed:.0f} s for 10 episodes with --wait-s 3 after the server died: {errors}"
    assert all("ServerUnavailable" in e for e in errors), errors
    assert sum("found gone by an earlier episode" in e for e in errors) >= len(errors) - workers, errors
    assert code == 1 and f"{len(errors)} of 10 episodes ended in an error" in err, (code, err)


def test_a_simulator_is_its_environment_class_on_the_shared_evaluation(server, tmp_path, capsys):
    import json

    out = tmp_path / "grey"
    argv = ["--port", str(server.port), "--episodes", "2", "--replan-steps", "3", "--mode", "none", "--out", str(out)]
    assert grey_room(argv) == 0
    records = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert [r["episode"] for r in sorted(records, key=lambda r: r["episode"])] == [0, 1]
    assert all(r["steps"] == 7 and r["suite"] == "grey" and r["mode"] == "none" and "total" in r for r in records)
    assert json.loads((out / "settings.json").read_text())["bar"] == 0.0
    assert grey_room(argv) == 0 and "2 already in" in capsys.readouterr().out  # resumed, nothing rerun
    # a simulated delay the server's chunks cannot cover is one line before any episode
    assert grey_room([*argv[:-1], str(tmp_path / "late"), "--simulated-delay-steps", "4"]) == 2
    assert "needs chunks of 11 actions; this server's have 10" in capsys.readouterr().err


def test_a_simulated_delay_runs_and_is_part_of_the_settings(server, tmp_path):
    import json

    out = tmp_path / "delayed"
    argv = ["--port", str(server.port), "--episodes", "1", "--replan-steps", "4", "--simulated-delay-steps", "2",
            "--out", str(out)]
    assert grey_room(argv) == 0
    (record,) = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert record["status"] in ("success", "failure") and record["steps"] == 7
    assert json.loads((out / "settings.json").read_text())["simulated_delay_steps"] == 2
    assert grey_room(argv[:-4] + ["--out", str(out)]) == 2  # the same --out without the delay is refused


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_server_gone_before_a_workers_first_connection_makes_error_records_not_a_traceback(server):
    """The start-up check saw the server; it is gone when the workers connect: every episode is an error
    record naming the cause, and the driver returns."""
    import argparse

    from cofact_client import connect
    from cofact_client.metadata import ServerMetadata
    from cofact_sim import evaluation_settings
    from cofact_sim.evaluation import add_subcommand, run_jobs

    with connect("127.0.0.1", server.port, "ws") as policy:
        meta = ServerMetadata.from_wire(policy.metadata)
    parser = argparse.ArgumentParser()
    add_subcommand(parser.add_subparsers(), GreyRoom)
    args = parser.parse_args(["grey", "--port", str(free_port()), "--wait-s", "0.5", "--workers", "2"])
    evaluation = evaluation_settings.from_args(args, GreyOptions)
    records: list[dict] = []
    specs = GreyRoom.episodes(evaluation, GreyRoom.prepare(evaluation, meta))[:3]
    run_jobs(GreyRoom, GreyRoom.prepare(evaluation, meta), specs, evaluation, meta, records.append)
    assert sorted(r["episode"] for r in records) == [0, 1, 2]
    assert all(r["status"] == "error" and "ServerUnavailable" in r["error"] and r["suite"] == "grey"
               for r in records)


def test_every_simulator_writes_run_json_and_records_what_was_asked_and_the_policy_time(server, tmp_path):
    import json

    import numpy

    from cofact_sim.evaluation import RECORDED_PACKAGES

    out = tmp_path / "asked"
    assert grey_room(["--port", str(server.port), "--episodes", "1", "--mode", "none", "--api-key", "k3y",
                      "--out", str(out)]) == 0
    (record,) = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert record["requested"] == {"mode": "none", "gamma": 0.0, "beta": 0.0} and record["policy_s"] > 0
    run = json.loads((out / "run.json").read_text())
    assert run["config"]["mode"] == "none" and run["server"]["checkpoint"] and "k3y" not in json.dumps(run)
    assert run["packages"]["numpy"] == numpy.__version__ and set(run["packages"]) <= set(RECORDED_PACKAGES)


def test_the_rtc_inputs_reach_a_real_server_and_it_answers(server, make_libero_observation):
    from cofact_client.websocket_policy import WebsocketPolicy

    with WebsocketPolicy("127.0.0.1", server.port) as policy:
        broker = ChunkBroker(policy, replan_steps=4, delay_steps=2, send_rtc=True)
        actions = [broker.infer(make_libero_observation(t))["actions"] for t in range(14)]
    assert broker.requests == 3 and all(a.shape == (7,) for a in actions)
    assert broker.last_rtc.prefix_actions.shape == (4, 7) and broker.last_rtc.delay == 2


def test_the_flags_are_parsed_once_into_a_frozen_evaluation_that_nothing_below_the_command_sees_as_flags():
    """The command (`evaluation.run`) and the parser of its flags (`evaluation_settings`) are the only functions
    of the simulators' evaluation path that take the parsed flags; the rest takes the typed, frozen Evaluation."""
    import argparse
    import ast
    import dataclasses
    import pickle
    import re
    from pathlib import Path

    from cofact_sim import evaluation_settings
    from cofact_sim.evaluation import add_subcommand

    sim = Path(__file__).resolve().parents[1] / "sim_clients" / "cofact_sim"
    allowed = {("evaluation.py", "run"), ("evaluation_settings.py", "from_args"),
               ("evaluation_settings.py", "options_from_args")}
    seen = set()
    for path in sim.glob("*.py"):
        tree = ast.parse(path.read_text())
        for fn in (n for n in ast.walk(tree) if isinstance(n, ast.FunctionDef | ast.AsyncFunctionDef)):
            annotations = " ".join(ast.unparse(a.annotation) for a in fn.args.args if a.annotation)
            if "Namespace" in annotations:
                seen.add((path.name, fn.name))
        assert not re.search(r"getattr\(args, [^,()]+, ", path.read_text()), path.name  # no probing for a flag
    assert seen == allowed, seen - allowed

    parser = argparse.ArgumentParser()
    add_subcommand(parser.add_subparsers(), GreyRoom)
    args = parser.parse_args(["grey", "--bar", "0.5", "--mode", "opg", "--rtc", "--simulated-delay-steps", "2"])
    evaluation = evaluation_settings.from_args(args, GreyRoom.Options)
    assert evaluation.options == GreyOptions(bar=0.5) and evaluation.params == {"mode": "opg", "gamma": 2.0, "beta": 0.0}
    assert (evaluation.chunking.delay_steps, evaluation.chunking.rtc, evaluation.connection.port) == (2, True, None)
    with pytest.raises(dataclasses.FrozenInstanceError):
        evaluation.seed = 8
    assert pickle.loads(pickle.dumps(evaluation)) == evaluation  # what spawned workers and Ray tasks receive
