"""A connected lerobot Robot as the robot loop's RobotEnvironment (cofact_client.runtime.robot).

- state: the robot's scalar observation features, in its order (what lerobot-record writes as observation.state);
- cameras: its image features (H, W, 3), in its order unless the command line picks them;
- an action: its action features, in its order; the measured position of each is the observation of the same name
  (an entry it does not observe, a velocity say, starts from 0, its stop);
- declared limits: lerobot's `joint_limits` convention of its arm configs (motor -> (low, high), the action key being
  the motor's name or `motor.pos`), where the robot's config has one;
- feedback: a get_observation that fails, or takes longer than the loop's feedback deadline, is stale.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from cofact_client.runtime.action_limits import ActionLimits
from cofact_client.runtime.robot import RobotReading

log = logging.getLogger(__name__)


def declared_limits(robot, max_speed: float | None = None) -> ActionLimits:
    """The action's limits as the robot's config declares them (none: unbounded), with a rate limit."""
    limits = ActionLimits.unbounded(len(robot.action_features), max_speed)
    joint_limits = getattr(robot.config, "joint_limits", None) or {}  # lerobot's arms that have them
    low, high = limits.low.copy(), limits.high.copy()
    for i, key in enumerate(robot.action_features):
        bound = joint_limits.get(key, joint_limits.get(key.removesuffix(".pos")))
        if bound is not None:
            low[i], high[i] = float(bound[0]), float(bound[1])
    return ActionLimits(low, high, limits.max_speed)


class LerobotRobot:
    def __init__(self, robot, cameras: Sequence[str] | None = None, clock: Callable[[], float] = time.monotonic):
        features = robot.observation_features
        self.robot, self.clock = robot, clock
        self.state_keys = tuple(k for k, v in features.items() if not isinstance(v, tuple))
        images = tuple(k for k, v in features.items() if isinstance(v, tuple) and len(v) == 3)
        unknown = [c for c in cameras or () if c not in images]
        if unknown:
            raise ValueError(f"{robot.name} has no camera {', '.join(unknown)}; its cameras: "
                             f"{', '.join(images) or 'none'}")
        self.cameras = tuple(cameras) if cameras else images
        self.action_keys = tuple(robot.action_features)
        self.action_dims = self.motion_dims = len(self.action_keys)
        self._observation: dict[str, Any] = {}
        self._position = np.zeros(self.action_dims)

    def read(self) -> RobotReading:
        started = self.clock()
        try:
            obs = self.robot.get_observation()
        except (ConnectionError, TimeoutError, OSError, RuntimeError) as exc:  # lerobot's device errors among them
            log.warning("%s: no observation: %s", self.robot, exc)
            return RobotReading(np.zeros(len(self.state_keys)), self._position, 0.0, ok=False)
        self._observation = obs
        self._position = np.array([float(obs.get(k, 0.0)) for k in self.action_keys])
        return RobotReading(np.array([float(obs[k]) for k in self.state_keys]), self._position, started)

    def images(self) -> dict[str, np.ndarray]:
        return {name: np.asarray(self._observation[name]) for name in self.cameras}

    def command(self, target: np.ndarray) -> None:
        self.robot.send_action({k: float(v) for k, v in zip(self.action_keys, target, strict=True)})

    def hold(self) -> None:
        """Command the last measured position (0 for what it does not observe)."""
        self.command(self._position)
