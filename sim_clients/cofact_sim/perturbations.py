"""LIBERO-Plus-style perturbations applied on the client side, seeded, re-applied after every reset.

Seven categories, each with a severity in [0, 1] (1 = the strongest we apply):
camera (agent-view pose and field of view), robot (initial joint noise), language (instruction
paraphrases), light (intensity, direction, colour), background (table/floor/wall texture swaps and
colour shifts), noise (Gaussian noise, blur, JPEG artefacts on the images sent), layout (non-target
objects displaced through their free joints).
"""

from __future__ import annotations

import io
import re
from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageFilter

CATEGORIES = ("camera", "robot", "language", "light", "background", "noise", "layout")
BACKGROUND_MATERIALS = ("floorplane", "table_texture", "table_mat", "walls_mat", "table_legs")


@dataclass(frozen=True)
class PerturbationSpec:
    category: str
    severity: float = 1.0

    @property
    def label(self) -> str:
        return f"{self.category}:{self.severity:g}"

    @classmethod
    def parse(cls, text: str) -> list[PerturbationSpec]:
        """"camera", "light:0.5" or "all" (every category at severity 1, or at the given one)."""
        name, _, sev = text.partition(":")
        try:
            severity = float(sev) if sev else 1.0
        except ValueError:
            raise ValueError(f"--perturb {text!r}: severity must be a number") from None
        if not 0.0 <= severity <= 1.0:
            raise ValueError(f"--perturb {text!r}: severity must be in [0, 1]")
        if name == "all":
            return [cls(c, severity) for c in CATEGORIES]
        if name not in CATEGORIES:
            raise ValueError(f"--perturb {text!r}: unknown category; expected one of {CATEGORIES} or all")
        return [cls(name, severity)]


def episode_rng(seed: int, task_id: int, episode: int, spec: PerturbationSpec) -> np.random.Generator:
    """The same perturbation for the same (seed, task, episode, category), whatever ran before."""
    return np.random.default_rng([seed, task_id, episode, CATEGORIES.index(spec.category)])


# --------------------------------------------------------------------------- scene (after reset)
def apply_to_scene(env, spec: PerturbationSpec, rng: np.random.Generator) -> None:
    """Change the simulated scene in place; call after every reset (a hard reset rebuilds the model)."""
    s = spec.severity
    inner = env.env
    sim, model = inner.sim, inner.sim.model
    if spec.category == "camera":
        cam = model.camera_name2id("agentview")
        model.cam_pos[cam] += rng.normal(0.0, 0.04 * s, 3)
        model.cam_quat[cam] = _quat_mul(model.cam_quat[cam], _small_rotation(rng, np.deg2rad(4.0) * s))
        model.cam_fovy[cam] = float(np.clip(model.cam_fovy[cam] + rng.uniform(-8, 8) * s, 20, 120))
    elif spec.category == "light":
        n = model.nlight
        model.light_diffuse[:] = np.clip(model.light_diffuse * rng.uniform(1 - 0.6 * s, 1 + 0.4 * s, (n, 3)), 0, 1)
        d = model.light_dir + rng.normal(0.0, 0.5 * s, (n, 3))
        model.light_dir[:] = d / np.linalg.norm(d, axis=1, keepdims=True).clip(1e-6)
    elif spec.category == "background":
        import mujoco

        ids = [i for i in range(model.nmat)
               if mujoco.mj_id2name(model._model, mujoco.mjtObj.mjOBJ_MATERIAL, i) in BACKGROUND_MATERIALS]  # noqa: SLF001
        role = mujoco.mjtTextureRole.mjTEXROLE_RGB if model.mat_texid.ndim == 2 else None
        texids = model.mat_texid[ids, role] if role is not None else model.mat_texid[ids]
        textured = [i for i, t in zip(ids, texids) if t >= 0]
        if len(textured) > 1 and rng.random() < s + 0.5:  # swap textures among the scene's own
            perm = rng.permutation(len(textured))
            current = [model.mat_texid[i, role] if role is not None else model.mat_texid[i] for i in textured]
            for i, j in zip(textured, perm):
                if role is not None:
                    model.mat_texid[i, role] = current[j]
                else:
                    model.mat_texid[i] = current[j]
        for i in ids:
            model.mat_rgba[i, :3] = np.clip(model.mat_rgba[i, :3] * rng.uniform(1 - 0.4 * s, 1 + 0.4 * s, 3), 0, 1)
    elif spec.category == "robot":
        robot = inner.robots[0]
        idx = np.asarray(robot._ref_joint_pos_indexes)  # noqa: SLF001
        q = sim.data.qpos[idx] + rng.normal(0.0, 0.08 * s, len(idx))
        low, high = model.jnt_range[robot._ref_joint_indexes].T  # noqa: SLF001
        sim.data.qpos[idx] = np.clip(q, low, high)
        sim.forward()
    elif spec.category == "layout":
        targets = set(getattr(inner, "obj_of_interest", []))
        for name in inner.objects_dict:
            if name in targets:
                continue
            joint = f"{name}_joint0"
            if joint not in [model.joint_id2name(i) for i in range(model.njnt)]:
                continue
            qpos = sim.data.get_joint_qpos(joint).copy()
            qpos[:2] += rng.uniform(-0.06, 0.06, 2) * s
            sim.data.set_joint_qpos(joint, qpos)
        sim.forward()


def _small_rotation(rng: np.random.Generator, angle_std: float) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = rng.normal(0.0, angle_std)
    return np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])  # MuJoCo's (w, x, y, z)


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    q = np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                  w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])
    return q / np.linalg.norm(q)


# --------------------------------------------------------------------------- images sent
def apply_to_image(image: np.ndarray, spec: PerturbationSpec, rng: np.random.Generator) -> np.ndarray:
    """Sensor noise on one uint8 image: Gaussian noise, blur and JPEG artefacts, scaled by severity."""
    if spec.category != "noise" or spec.severity == 0:
        return image
    s = spec.severity
    noisy = image.astype(np.float32) + rng.normal(0.0, 20.0 * s, image.shape)
    pil = Image.fromarray(np.clip(noisy, 0, 255).astype(np.uint8))
    pil = pil.filter(ImageFilter.GaussianBlur(radius=1.5 * s))
    buf = io.BytesIO()
    pil.save(buf, format="JPEG", quality=int(95 - 75 * s))
    return np.asarray(Image.open(io.BytesIO(buf.getvalue())).convert("RGB"))


# --------------------------------------------------------------------------- instruction
SYNONYMS = {
    "put": ["place", "set"], "pick up": ["grab", "take"], "pick": ["grab", "take"], "open": ["pull open"],
    "close": ["shut"], "turn on": ["switch on"], "push": ["shove"], "move": ["shift"], "bowl": ["dish"],
    "plate": ["dish"], "top": ["upper"], "bottom": ["lower"], "middle": ["center"],
}
DISTRACTORS = ["and ignore the other objects", "while keeping the arm steady", "without touching anything else",
               "carefully", "please"]


def apply_to_prompt(text: str, spec: PerturbationSpec, rng: np.random.Generator) -> str:
    """Paraphrase: synonyms, word order, "put ... on" -> "pick ... into", a distractor clause."""
    if spec.category != "language" or spec.severity == 0:
        return text
    s = spec.severity
    out = text.strip()
    m = re.match(r"^put (the .+?) (on|in|into|on top of) (the .+)$", out)
    if m and rng.random() < 0.5 * s + 0.25:
        out = (f"pick {m.group(1)} into {m.group(3)}" if rng.random() < 0.5
               else f"{m.group(2)} {m.group(3)}, put {m.group(1)}")
    for word, choices in SYNONYMS.items():
        if re.search(rf"\b{word}\b", out) and rng.random() < 0.6 * s:
            out = re.sub(rf"\b{word}\b", choices[int(rng.integers(len(choices)))], out, count=1)
    if rng.random() < 0.7 * s:
        out = f"{out} {DISTRACTORS[int(rng.integers(len(DISTRACTORS)))]}"
    if out == text.strip():  # a language perturbation always changes the words
        out = f"{out} {DISTRACTORS[int(rng.integers(len(DISTRACTORS)))]}"
    return out
