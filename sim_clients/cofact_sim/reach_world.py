"""A confounded 2-D reaching world: a top-down image of coloured shapes and a gripper, an
instruction naming one object, success when the gripper ends on it.

The confounder: one object is visually dominant (larger, brighter, or at a habitual place). In
training data the named target is the dominant object with probability `confounder_rate`; the
evaluation splits separate the cases language must win:
  aligned     the target is the dominant object
  conflict    a non-dominant object is named: language must override vision
  ood         unseen table colours and texture, an extra distractor
  paraphrase  instruction wordings not used in training
Pure numpy + PIL; coordinates are in [0, 1]^2 with (0, 0) at the top-left of the image.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

import numpy as np
from PIL import Image, ImageDraw

COLOURS = {"red": (220, 40, 40), "green": (40, 170, 60), "blue": (40, 80, 220), "yellow": (230, 200, 40),
           "purple": (150, 60, 190), "orange": (240, 130, 30)}
SHAPES = ("square", "circle", "triangle")
SPLITS = ("train", "aligned", "conflict", "ood", "paraphrase")
# the splits an evaluation runs; a split's place here is the number its scenes' and requests' seeds hold
EVAL_SPLITS = SPLITS[1:]
CONFOUNDERS = ("size", "brightness", "place")
# "position": an action is where the gripper should go (it moves there at most max_step per step);
# "delta": an action is the gripper's move. Position actions leave only "which object?" to learn.
ACTION_SPACES = ("position", "delta")
TRAIN_TEMPLATES = ("move to the {colour} {shape}", "move to the {colour} one")
PARAPHRASE_TEMPLATES = ("go over to the {colour} {shape}", "reach the {colour} {shape}", "touch the {colour} one",
                        "bring the gripper to the {colour} object")
TRAIN_TABLE = (200, 200, 200)
OOD_TABLES = ((120, 90, 60), (60, 110, 70), (70, 70, 120))
HABITUAL_PLACE = np.array([0.22, 0.22])
LAYOUTS = ("slots", "free")
# "slots": objects sit (with a little jitter) at the centres of the four quadrants; "free": anywhere.
SLOTS = np.array([[0.25, 0.25], [0.75, 0.25], [0.25, 0.75], [0.75, 0.75]])


@dataclass(frozen=True)
class WorldConfig:
    n_objects: int = 3
    colour_only: bool = True  # instructions name the colour only ("move to the red one")
    n_colours: int = len(COLOURS)  # the first n of COLOURS; fewer colours are quicker to ground
    layout: str = "free"
    image_size: int = 64
    object_radius: tuple[float, float] = (0.07, 0.10)
    confounder: str = "size"
    salience: float = 0.8  # how dominant the dominant object looks (size factor - 1, brightness, ...)
    confounder_rate: float = 0.9  # training: P(target is the dominant object)
    action_space: str = "position"
    max_step: float = 0.08  # largest gripper move per action
    chunk: int = 10
    max_steps: int = 30
    success_radius: float = 0.1  # about an object's radius: the gripper ends on the object

    def __post_init__(self) -> None:
        if self.confounder not in CONFOUNDERS:
            raise ValueError(f"confounder must be one of {CONFOUNDERS}, got {self.confounder!r}")
        if self.action_space not in ACTION_SPACES:
            raise ValueError(f"action_space must be one of {ACTION_SPACES}, got {self.action_space!r}")
        if self.layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {LAYOUTS}, got {self.layout!r}")
        if not 2 <= self.n_colours <= len(COLOURS):
            raise ValueError(f"n_colours must be in [2, {len(COLOURS)}]")
        # colours are unique within a scene, and ood adds one more object
        if not 2 <= self.n_objects <= min(self.n_colours, len(COLOURS) - 1):
            raise ValueError(f"n_objects must be in [2, {min(self.n_colours, len(COLOURS) - 1)}]")
        if self.layout == "slots" and self.n_objects + 1 > len(SLOTS):
            raise ValueError(f"the slots layout holds at most {len(SLOTS) - 1} objects (plus ood's distractor)")


def world_settings(record: dict | None) -> dict:
    """WorldConfig's fields from a recorded world (JSON: unknown keys dropped, lists back to tuples)."""
    known = {f.name for f in fields(WorldConfig)}
    return {k: tuple(v) if isinstance(v, list) else v for k, v in (record or {}).items() if k in known}


@dataclass(frozen=True)
class WorldObject:
    colour: str
    shape: str
    position: np.ndarray
    radius: float
    brightness: float = 1.0


@dataclass
class Scene:
    objects: list[WorldObject]
    target: int
    dominant: int
    instruction: str
    gripper: np.ndarray
    table: tuple[int, int, int] = TRAIN_TABLE
    texture_seed: int | None = None
    steps: int = 0
    trail: list[np.ndarray] = field(default_factory=list)

    @property
    def target_object(self) -> WorldObject:
        return self.objects[self.target]


def _instruction(obj: WorldObject, templates: tuple[str, ...], colour_only: bool, rng: np.random.Generator) -> str:
    usable = [t for t in templates if colour_only == ("{shape}" not in t)] or list(templates)
    return usable[int(rng.integers(len(usable)))].format(colour=obj.colour, shape=obj.shape)


def eval_split_number(split: str) -> int:
    """The number an evaluation split's seeds hold, its place in EVAL_SPLITS: every evaluator draws episode e's scene
    from (seed, number, e) and the noise of its request at step t from (seed, number, e, t)."""
    if split not in EVAL_SPLITS:
        raise ValueError(f"unknown evaluation split {split!r}; expected one of {EVAL_SPLITS}")
    return EVAL_SPLITS.index(split)


def sample_scene(cfg: WorldConfig, split: str, rng: np.random.Generator) -> Scene:
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; expected one of {SPLITS}")
    n = cfg.n_objects + (1 if split == "ood" else 0)
    palette = list(COLOURS)[: max(cfg.n_colours, n)]  # ood's extra distractor may bring an unseen colour
    colours = rng.choice(palette, size=n, replace=False)  # colours are unique: colour-only names one object
    if cfg.layout == "slots":
        positions = SLOTS[rng.choice(len(SLOTS), size=n, replace=False)] + rng.uniform(-0.03, 0.03, (n, 2))
    else:
        positions = _spread_positions(n, rng)
    objects = [WorldObject(str(c), SHAPES[int(rng.integers(len(SHAPES)))], positions[i],
                           float(rng.uniform(*cfg.object_radius))) for i, c in enumerate(colours)]
    dominant = int(rng.integers(n))
    objects[dominant] = _make_dominant(objects[dominant], cfg)
    if cfg.confounder == "place" and cfg.layout == "slots":  # the habitual place is the first slot
        home = int(np.argmin(np.linalg.norm(positions - SLOTS[0], axis=1)))
        if home != dominant and np.linalg.norm(positions[home] - SLOTS[0]) < 0.1:  # swap places
            objects[home] = replace(objects[home], position=objects[dominant].position)
        objects[dominant] = replace(objects[dominant], position=SLOTS[0] + rng.uniform(-0.03, 0.03, 2))
    elif cfg.confounder == "place":
        objects[dominant] = replace(objects[dominant], position=HABITUAL_PLACE + rng.normal(0, 0.03, 2))
    if split in ("aligned",):
        target = dominant
    elif split in ("conflict", "ood", "paraphrase"):
        target = int(rng.choice([i for i in range(n) if i != dominant]))
    else:  # train
        target = dominant if rng.random() < cfg.confounder_rate else int(rng.integers(n))
    templates = PARAPHRASE_TEMPLATES if split == "paraphrase" else TRAIN_TEMPLATES
    gripper = rng.uniform(0.1, 0.9, 2)
    table = OOD_TABLES[int(rng.integers(len(OOD_TABLES)))] if split == "ood" else TRAIN_TABLE
    return Scene(objects, target, dominant, _instruction(objects[target], templates, cfg.colour_only, rng), gripper,
                 table, int(rng.integers(2**31)) if split == "ood" else None)


def _spread_positions(n: int, rng: np.random.Generator, min_gap: float = 0.25) -> np.ndarray:
    for _ in range(1000):
        p = rng.uniform(0.15, 0.85, (n, 2))
        d = np.linalg.norm(p[:, None] - p[None], axis=-1) + np.eye(n)
        if d.min() >= min_gap:
            return p
    return p


def _make_dominant(obj: WorldObject, cfg: WorldConfig) -> WorldObject:
    if cfg.confounder == "size":
        return replace(obj, radius=obj.radius * (1.0 + cfg.salience))
    if cfg.confounder == "brightness":
        return replace(obj, brightness=1.0 + cfg.salience)
    return obj


def render(scene: Scene, cfg: WorldConfig) -> np.ndarray:
    """The top-down camera image, uint8 [S, S, 3]."""
    s = cfg.image_size
    img = Image.new("RGB", (s, s), scene.table)
    if scene.texture_seed is not None:  # an unseen table texture
        noise = np.random.default_rng(scene.texture_seed).integers(-25, 26, (s, s, 1))
        img = Image.fromarray(np.clip(np.asarray(img).astype(int) + noise, 0, 255).astype(np.uint8))
    draw = ImageDraw.Draw(img)
    dim = 1.0 if cfg.confounder != "brightness" else 0.65  # non-dominant objects look duller
    for i, obj in enumerate(scene.objects):
        factor = obj.brightness * (1.0 if i == scene.dominant or cfg.confounder != "brightness" else dim)
        colour = tuple(int(min(255, c * factor)) for c in COLOURS[obj.colour])
        cx, cy, r = obj.position[0] * s, obj.position[1] * s, obj.radius * s
        if obj.shape == "square":
            draw.rectangle([cx - r, cy - r, cx + r, cy + r], fill=colour)
        elif obj.shape == "circle":
            draw.ellipse([cx - r, cy - r, cx + r, cy + r], fill=colour)
        else:
            draw.polygon([(cx, cy - r), (cx - r, cy + r), (cx + r, cy + r)], fill=colour)
    gx, gy = scene.gripper * s
    g = max(2.0, 0.04 * s)
    draw.line([gx - g, gy, gx + g, gy], fill=(0, 0, 0), width=max(1, s // 32))
    draw.line([gx, gy - g, gx, gy + g], fill=(0, 0, 0), width=max(1, s // 32))
    return np.asarray(img)


def step(scene: Scene, action: np.ndarray, cfg: WorldConfig) -> None:
    """Move the gripper towards a 2-D position (or by a 2-D delta), at most max_step, inside the table."""
    a = np.asarray(action, dtype=np.float64)[:2]
    if not np.isfinite(a).all():
        a = scene.gripper if cfg.action_space == "position" else np.zeros(2)
    delta = a - scene.gripper if cfg.action_space == "position" else a
    norm = np.linalg.norm(delta)
    if norm > cfg.max_step:
        delta = delta * cfg.max_step / norm
    scene.gripper = np.clip(scene.gripper + delta, 0.0, 1.0)
    scene.trail.append(scene.gripper.copy())
    scene.steps += 1


def success(scene: Scene, cfg: WorldConfig) -> bool:
    return bool(np.linalg.norm(scene.gripper - scene.target_object.position) <= cfg.success_radius)


def expert_chunk(scene: Scene, cfg: WorldConfig, rng: np.random.Generator | None = None) -> np.ndarray:
    """The scripted expert's next `chunk` actions: straight to the target at full speed, then stay."""
    if cfg.action_space == "position":
        out = np.repeat(scene.target_object.position[None].astype(np.float64), cfg.chunk, axis=0)
        return out + (rng.normal(0, 0.005, out.shape) if rng is not None else 0.0)
    pos = scene.gripper.copy()
    out = np.zeros((cfg.chunk, 2))
    for k in range(cfg.chunk):
        to_go = scene.target_object.position - pos
        dist = np.linalg.norm(to_go)
        delta = to_go if dist <= cfg.max_step else to_go / dist * cfg.max_step
        if rng is not None:
            delta = delta + rng.normal(0, 0.005, 2)
        out[k] = delta
        pos = np.clip(pos + delta, 0, 1)
    return out
