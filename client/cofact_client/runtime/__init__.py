"""The client runtime, shaped like openpi-client's: an Environment (reset, observe, apply an action,
done/success) runs on one episode loop (Runtime) with an agent that answers one action per step. The
agent is a chunk broker wrapping the server's Policy: ChunkBroker (replan every k, an optional
simulated inference delay) or RealTimeChunkBroker (the next request in the background, for robots).
Subscribers hear the episode's start, steps and end; SmoothnessMeter measures the chunk seams
and the jerk of what ran. A robot runs on the robot loop (robot_loop.RobotLoop): a RobotEnvironment behind a
SafetyFilter (robot.py) at a fixed rate, with the action watchdog and the report. Imports no simulator and no torch."""

from cofact_client.rtc_inputs import RtcInputs
from cofact_client.runtime.broker import Chunk, ChunkBroker, ChunkExhaustedError
from cofact_client.runtime.environment import Environment
from cofact_client.runtime.episode import EpisodeResult
from cofact_client.runtime.loop import Agent, FixedRate, Runtime
from cofact_client.runtime.realtime import RealTimeChunkBroker
from cofact_client.runtime.smoothness import SmoothnessMeter, smoothness
from cofact_client.runtime.subscriber import Subscriber

__all__ = ["Agent", "Chunk", "ChunkBroker", "ChunkExhaustedError", "Environment", "EpisodeResult", "FixedRate",
           "RealTimeChunkBroker", "RtcInputs", "Runtime", "SmoothnessMeter", "Subscriber", "smoothness"]
