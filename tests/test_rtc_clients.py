"""Real-time chunking from the clients: --rtc on reach and piper sends the leftover actions and the delay,
the server uses them, gRPC carries them as RTCInputs, and the smoothness figures (seams, jerk, the safety
layer's limited commands) land in the episode records and the PiPer report."""

import argparse
import json
import subprocess
import uuid

import numpy as np
import pytest

from cofact_client.runtime import ChunkBroker, SmoothnessMeter, smoothness
from cofact_server.serving import launch


# ------------------------------------------------------------------ the figures on hand-made actions
def test_seams_steps_and_jerk_of_a_hand_made_episode():
    a = [np.array(v, float) for v in ([0, 0], [1, 0], [2, 0], [5, 4], [6, 4])] + [None, np.array([7, 4.0])]
    chunks = [1, 1, 1, 2, 2, 2, 2]
    f = smoothness(a, chunks, order=2)
    # one seam, [2, 0] -> [5, 4]: |(3, 4)| = 5; within a chunk each step moves 1 (the step after the hold too)
    assert (f["seams"], f["seam_mean"], f["seam_max"]) == (1, 5.0, 5.0)
    assert f["step_mean"] == pytest.approx(1.0)
    # second differences over the run before the hold: (0,0), (2,4), (-2,-4) -> 0, sqrt(20), sqrt(20); the
    # one action after the hold starts a new run
    assert f["jerk_mean"] == pytest.approx(2 * np.sqrt(20) / 3) and f["jerk_order"] == 2
    third = smoothness(a, chunks, order=3)  # positions: the third differences (2, 4) and (-4, -8)
    assert third["jerk_mean"] == pytest.approx((np.sqrt(20) + np.sqrt(80)) / 2)
    only_x = smoothness(a, chunks, order=2, dims=1)  # the leading dims only
    assert only_x["seam_mean"] == 3.0
    empty = smoothness([None, np.zeros(2)], [0, 1])
    assert empty["seams"] == 0 and empty["seam_mean"] is None and empty["jerk_mean"] is None


def test_the_meter_reads_the_chunk_switches_from_the_broker():
    class Chunks:
        def __init__(self):
            self.horizon, self.n = 4, 0

        def infer(self, obs, **kwargs):
            self.n += 1
            return {"actions": np.array([[10 * self.n + i, 0] for i in range(self.horizon)], np.float32)}

    broker = ChunkBroker(Chunks(), replan_steps=3)
    meter = SmoothnessMeter(broker, order=2)
    meter.on_episode_start()
    broker.reset()
    for t in range(7):
        meter.on_step(t, None, broker.infer({})["actions"])
    # 10, 11, 12 | 20, 21, 22 | 30: two seams of 8
    f = meter.figures()
    assert f["seams"] == 2 and f["seam_mean"] == pytest.approx(8.0) and f["step_mean"] == pytest.approx(1.0)


def test_a_shorter_rtc_horizon_guides_fewer_actions_but_never_fewer_than_the_delay():
    class Chunks:
        def infer(self, obs, **kwargs):
            self.last = kwargs
            return {"actions": np.zeros((10, 2), np.float32)}

    sent = []
    for horizon in (None, 3, 1):
        policy = Chunks()
        broker = ChunkBroker(policy, 2, delay_steps=2, send_rtc=True, rtc_horizon=horizon)
        for _ in range(3):
            broker.infer({})
        rtc = policy.last["rtc"]  # the second request: 8 actions left of the first chunk
        sent.append((len(rtc["prefix_actions"]), rtc["delay"], rtc["horizon"]))
    assert sent == [(8, 2, 8), (8, 2, 3), (8, 2, 2)]
    with pytest.raises(ValueError, match="rtc_horizon"):
        ChunkBroker(Chunks(), 2, rtc_horizon=0)


# ------------------------------------------------------------------ reach --rtc on a real server
@pytest.fixture(scope="module")
def reach_server(tmp_path_factory):
    log = tmp_path_factory.mktemp("reach-server") / "serve.log"
    s = launch.start_server("--ckpt", "reach", "--threads", "1", "--device", "cpu", stdout=open(log, "w"),
                            stderr=subprocess.STDOUT)
    try:
        s.wait_ready(300)
    except RuntimeError as exc:
        s.stop()
        raise RuntimeError(f"{exc}:\n{log.read_text()}") from None
    yield s
    s.stop()


def reach(server, out, *extra):
    from cofact_sim.evaluation import add_evaluation_arguments
    from cofact_sim.evaluation import run as evaluate
    from cofact_sim.reach_env import ReachEnvironment

    p = argparse.ArgumentParser()
    add_evaluation_arguments(p, ReachEnvironment)
    return evaluate(p.parse_args(["--split", "aligned", "--episodes", "2", "--port", str(server.port), "--mode", "none",
                             "--beta", "0", "--replan-steps", "2", "--out", str(out), *extra]),
                    ReachEnvironment)


def records(out):
    return sorted((json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()),
                  key=lambda r: r["episode"])


@pytest.mark.slow  # a reach server of its own, or the fake arm's real-time loop
def test_reach_rtc_is_sent_recorded_and_changes_the_seams(reach_server, tmp_path):
    naive, rtc = tmp_path / "naive", tmp_path / "rtc"
    assert reach(reach_server, naive, "--simulated-delay-steps", "4") == 0
    assert reach(reach_server, rtc, "--simulated-delay-steps", "4", "--rtc") == 0
    settings = json.loads((rtc / "settings.json").read_text())
    assert settings["rtc"] is True and settings["simulated_delay_steps"] == 4
    assert "rtc" not in json.loads((naive / "settings.json").read_text())  # only when set: old logs still resume
    a, b = records(naive), records(rtc)
    for r in a + b:
        assert r["status"] in ("success", "failure") and r["seams"] == 4 and r["jerk_order"] == 2
        assert r["seam_mean"] > 0 and r["seam_max"] >= r["seam_mean"] and r["jerk_mean"] > 0
    # the same scenes and noise seeds: only the RTC inputs differ, and the server used them
    assert [r["seam_mean"] for r in a] != [r["seam_mean"] for r in b]
    assert reach(reach_server, rtc, "--simulated-delay-steps", "4") == 2  # the same --out without --rtc: refused
    short = tmp_path / "short"
    assert reach(reach_server, short, "--simulated-delay-steps", "2", "--rtc", "--rtc-horizon", "2") == 0
    assert json.loads((short / "settings.json").read_text())["rtc_horizon"] == 2
    assert reach(reach_server, tmp_path / "no-rtc", "--rtc-horizon", "2") == 2  # a horizon without --rtc


@pytest.mark.slow  # a reach server of its own, or the fake arm's real-time loop
@pytest.mark.parametrize("transport", ["ws", "grpc"])
def test_the_broker_rtc_inputs_reach_the_server_on_both_transports(reach_server, transport):
    from cofact_client import connect
    from cofact_client.metadata import ServerMetadata
    from cofact_sim import reach_world as rw
    from cofact_sim.reach_env import ReachEnvironment
    from cofact_sim.simulator import EpisodeSpec

    port = reach_server.port if transport == "ws" else reach_server.grpc_port
    with connect("127.0.0.1", port, transport) as policy:
        meta = ServerMetadata.from_wire(policy.get_server_metadata())
        world = rw.WorldConfig(**rw.world_settings((meta.trained_on or {}).get("world")))
        chunks = {}
        for send in (False, True):
            env = ReachEnvironment(world, EpisodeSpec("aligned", 0, 0), meta, 7)
            broker = ChunkBroker(policy, 2, cofact={"mode": "none", "beta": 0.0}, request_kwargs=env.request_kwargs,
                                 delay_steps=2, send_rtc=send)
            replies = []
            for _ in range(8):
                action = broker.infer(env.observation())["actions"]
                env.apply_action(action)
                if broker.last_reply is not None and (not replies or broker.last_reply is not replies[-1]):
                    replies.append(broker.last_reply)
            chunks[send] = [r["actions"] for r in replies]
            assert broker.last_rtc is not None and broker.last_rtc.delay == 2
            assert broker.last_rtc.horizon == len(broker.last_rtc.prefix_actions) == 10 - 2 - 2
            if transport == "ws":  # the websocket reply echoes the RTC inputs it used; gRPC's does not
                assert ("rtc" in broker.last_reply["cofact"]) is send
                if send:
                    assert broker.last_reply["cofact"]["rtc"] == {"prefix_len": 6, "delay": 2, "horizon": 6}
    assert np.allclose(chunks[False][0], chunks[True][0])  # the first request has nothing to continue
    assert not np.allclose(chunks[False][1], chunks[True][1])  # the second is guided toward the leftover


@pytest.mark.slow  # a reach server of its own, or the fake arm's real-time loop
def test_grpc_rtc_bad_input_is_one_line_naming_the_field(reach_server):
    from cofact_client import InvalidRequestError
    from cofact_client.grpc_policy import GrpcPolicy
    from cofact_client.metadata import ServerMetadata

    with GrpcPolicy("127.0.0.1", reach_server.grpc_port) as policy:
        m = ServerMetadata.from_wire(policy.metadata)
        size = int(m.image_resolution[0])
        obs = {**{k: np.full((size, size, 3), 128, np.uint8) for k in m.image_keys},
               m.state_key: np.zeros(m.state_dim, np.float32), m.prompt_key: "move to the red object"}
        with pytest.raises(InvalidRequestError, match="cofact.rtc.prefix_actions: contains NaN"):
            policy.infer(obs, rtc={"prefix_actions": np.full((4, m.action_dim), np.nan, np.float32), "delay": 1,
                                   "horizon": 4})
        assert policy.infer(obs, rtc={"prefix_actions": np.zeros((4, m.action_dim), np.float32), "delay": 1,
                                      "horizon": 4})["actions"].shape == (m.chunk_size, m.action_dim)


# ------------------------------------------------------------------ piper --rtc on the fake arm
@pytest.mark.slow  # a reach server of its own, or the fake arm's real-time loop
def test_piper_rtc_on_the_fake_arm_reports_seams_and_clamps(server, tmp_path):
    from cofact_piper import piper_cli

    reports = {}
    for rtc in (False, True):
        out = tmp_path / ("rtc" if rtc else "naive")
        p = argparse.ArgumentParser()
        piper_cli.add_arguments(p)
        args = p.parse_args(["--task", "IV", "--port", str(server.port), "--fake-arm", "--fake-cameras", "--can",
                             f"vcan-{uuid.uuid4().hex[:8]}", "--max-steps", "40", "--record", str(out),
                             *(["--rtc"] if rtc else [])])
        assert piper_cli.run(args) == 0
        period_ms = 1000.0 / args.hz
        reports[rtc] = json.loads((out / "report.json").read_text())
    for rtc, r in reports.items():
        assert r["rtc"] is rtc and r["seams"] >= 3 and r["seam_max"] >= r["seam_mean"] > 0
        assert r["jerk_mean"] > 0 and 0 <= r["limited_commands"] <= r["policy_commands"] <= 40
        # each take-over index is its reply's round trip in whole control steps, rounded down: the mean sits within
        # one step below the mean latency (how many steps that is depends on how loaded the machine is)
        steps_of_latency = r["latency_ms_mean"] / period_ms
        assert r["latency_ms_mean"] > 0 and steps_of_latency - 1 - 1e-6 <= r["delay_steps_mean"] <= steps_of_latency + 1e-6


def test_the_rtc_horizon_defaults_to_the_replan_steps_for_guided_requests():
    import argparse

    from cofact_client.cli_args import FULL_OVERLAP, add_chunking_arguments, resolve_rtc_horizon

    p = argparse.ArgumentParser()
    add_chunking_arguments(p)
    meta = {"defaults": {"mode": "opg", "gamma": 2.0, "beta": 0.15}}
    for argv, cofact, expected in ((["--rtc"], {}, 5), (["--rtc"], {"mode": "cfg"}, 5),
                                   (["--rtc"], {"mode": "none"}, None), (["--rtc", "--rtc-horizon", "full"], {},
                                                                         FULL_OVERLAP),
                                   (["--rtc", "--rtc-horizon", "3"], {}, 3), ([], {}, None)):
        args = p.parse_args(argv)
        resolve_rtc_horizon(args, meta, cofact)
        assert args.rtc_horizon == expected, (argv, cofact)
