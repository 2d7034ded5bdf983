"""A served LIBERO policy as the lab's tools ask it, in cofact-client libero's conventions: plain pi0.5 requests
(the agent and wrist views as the client sends them, the 8-dim state, the instruction) with a noise seed each, and
openpi's 5 actions executed from each chunk."""

from __future__ import annotations

import numpy as np

REPLAN_STEPS = 5  # openpi's LIBERO example, as cofact-client libero


def chunk(policy, prompt: str, agent: np.ndarray, wrist: np.ndarray, state: np.ndarray, noise: int) -> np.ndarray:
    """Plain pi0.5's chunk for one observation, with the request's noise seed."""
    reply = policy.infer({"observation/image": agent, "observation/wrist_image": wrist, "observation/state": state,
                          "prompt": prompt}, mode="none", gamma=0.0, beta=0.0, seed=noise)
    return np.asarray(reply["actions"], dtype=float)
