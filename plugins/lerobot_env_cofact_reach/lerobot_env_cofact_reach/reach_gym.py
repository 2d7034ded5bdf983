"""The confounded reaching world (cofact_sim.reach_world) as a lerobot env: `lerobot-eval --env.type=cofact_reach`.

The episodes are cofact-client reach's: episode e of a split is the scene drawn from (scene_seed, split, e), and
lerobot-eval's reset seed is the episode index, so `lerobot-eval --seed=0 --eval.n_episodes=N` meets the scenes of
`cofact-client reach --seed 7 --episodes N` (scene_seed 7, cofact-client's default). As there, an episode runs to the
world's step limit and succeeds when it ends within the success radius of the instructed object; lerobot-eval
counts a success at any step, so is_success is reported on the last step only. The world is the one a checkpoint
was trained on (its cofact_world.json), by default the bundled reach checkpoint's.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_IMAGE, OBS_STATE

from cofact_sim import reach_world as rw

CONDITIONS = rw.EVAL_SPLITS  # in the order cofact_sim.reach_env seeds scenes by


def training_world(world: str) -> rw.WorldConfig:
    """The world of a checkpoint (a bundled name or a directory holding cofact_world.json)."""
    from cofact_server.model.checkpoints.loading import resolve_checkpoint, training_record
    from cofact_server.model.lerobot_type.locate import CheckpointError

    try:
        record = training_record(resolve_checkpoint(world))
    except CheckpointError as exc:
        raise ValueError(f"env.world: {exc}") from None
    if record is None:
        raise ValueError(f"env.world: {world} has no cofact_world.json (the world a reach checkpoint was trained on)")
    return rw.WorldConfig(**rw.world_settings(record.get("world")))


class ReachGymEnv(gym.Env):
    """One reaching scene per episode; observations {"pixels": [H, W, 3] uint8, "agent_pos": [2] gripper}."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, world: rw.WorldConfig, split: str = "conflict", scene_seed: int = 7):
        if split not in CONDITIONS:
            raise ValueError(f"env.split: {split!r} is not one of {list(CONDITIONS)}")
        self.world, self.split, self.scene_seed = world, split, scene_seed
        size = world.image_size
        self.observation_space = gym.spaces.Dict({
            "pixels": gym.spaces.Box(0, 255, (size, size, 3), np.uint8),
            "agent_pos": gym.spaces.Box(0.0, 1.0, (2,), np.float32)})
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self._max_episode_steps = world.max_steps
        self.scene: rw.Scene | None = None
        self.episode = 0

    @property
    def task_description(self) -> str:
        return self.scene.instruction if self.scene is not None else ""

    task = task_description

    def reset(self, *, seed: int | None = None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            self.episode = int(seed)
        else:
            self.episode += 1
        rng = np.random.default_rng([self.scene_seed, CONDITIONS.index(self.split), self.episode])
        self.scene = rw.sample_scene(self.world, self.split, rng)
        return self._observation(), {"is_success": False}

    def step(self, action):
        rw.step(self.scene, np.asarray(action, dtype=np.float64), self.world)
        truncated = self.scene.steps >= self.world.max_steps
        success = bool(truncated and rw.success(self.scene, self.world))
        return self._observation(), float(success), False, truncated, {"is_success": success}

    def render(self):
        return rw.render(self.scene, self.world)

    def _observation(self) -> dict[str, np.ndarray]:
        return {"pixels": rw.render(self.scene, self.world),
                "agent_pos": np.asarray(self.scene.gripper, dtype=np.float32)}


@EnvConfig.register_subclass("cofact_reach")
@dataclass
class CofactReachEnv(EnvConfig):
    """--env.type=cofact_reach [--env.split=conflict] [--env.scene_seed=7] [--env.world=reach]."""

    task: str | None = "reach"
    fps: int = 10
    split: str = "conflict"
    scene_seed: int = 7
    world: str = "reach"
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(
        default_factory=lambda: {ACTION: ACTION, "agent_pos": OBS_STATE, "pixels": OBS_IMAGE})

    def __post_init__(self):
        if self.split not in CONDITIONS:
            raise ValueError(f"env.split: {self.split!r} is not one of {list(CONDITIONS)}")
        size = self._world().image_size
        self.features = {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(2,)),
                         "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(2,)),
                         "pixels": PolicyFeature(type=FeatureType.VISUAL, shape=(size, size, 3))}

    def _world(self) -> rw.WorldConfig:
        return training_world(str(Path(self.world)) if Path(self.world).exists() else self.world)

    @property
    def gym_kwargs(self) -> dict:
        return {"split": self.split, "scene_seed": self.scene_seed}

    def create_envs(self, n_envs: int, use_async_envs: bool = False):
        world = self._world()

        def make():
            return ReachGymEnv(world, self.split, self.scene_seed)

        from gymnasium.vector import AutoresetMode

        # lerobot's own envs reset in the step that ends an episode (its rollout loop expects that)
        vec = gym.vector.SyncVectorEnv([make for _ in range(n_envs)], autoreset_mode=AutoresetMode.SAME_STEP)
        return {self.type: {0: vec}}
