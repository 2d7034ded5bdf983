"""The state probe: does a served LIBERO policy read its own state, or only its cameras?

One episode (or several) is driven by the served policy as `cofact-client libero` drives it (the benchmark's
initial state, openpi's wait steps, 5 actions of each chunk, each request's noise seed from its step). At every
request the same observation is asked again, with the same noise seed, with the state's end-effector position
shifted by +-SHIFT metres along x, y and z, and once with both camera images black. The probe is how far the chunk's
mean position action moves (its L2 norm over dx, dy, dz): a policy that reads where its hand is answers a 10 cm
shift; one that only looks answers the black images and not the shift.

    cofact-serve --ckpt libero-object --threads 1 --port 8781 --grpc-port -1 &
    python -m cofact_lab.libero_state_probe --port 8781 --task 0 --episodes 2 --out runs/libero/state_probe/bundled
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from cofact_lab.libero_served import REPLAN_STEPS, chunk
from cofact_sim import libero_conventions as le
from cofact_sim.libero_environment import request_seed

AXES = {"x": 0, "y": 1, "z": 2}


VARIANTS = [f"{axis}{sign}" for axis in AXES for sign in "+-"] + ["black images"]


def asked(name: str, agent: np.ndarray, wrist: np.ndarray, state: np.ndarray, shift: float):
    """The observation of one variant: the state shifted along an axis, or the cameras black."""
    if name == "black images":
        return np.zeros_like(agent), np.zeros_like(wrist), state
    moved = state.copy()
    moved[AXES[name[0]]] += shift if name[1] == "+" else -shift
    return agent, wrist, moved


def probe_episode(policy, env, task, episode: int, seed: int, shift: float, max_steps: int) -> dict:
    """Drive one episode; at each request, the position action's move under every variant."""
    from cofact_lab.libero_expert import reset_episode

    obs = reset_episode(env, task, episode)
    rows, plan, done, step = [], [], False, 0
    while step < max_steps and not done:
        if not plan:
            agent, wrist = le.camera_images(obs)
            state = le.robot_state(obs)
            noise = request_seed(seed, task.task_id, episode, step)
            real = chunk(policy, task.instruction, agent, wrist, state, noise)
            base = real[:REPLAN_STEPS, :3].mean(0)
            moves = {name: float(np.linalg.norm(
                chunk(policy, task.instruction, *asked(name, agent, wrist, state, shift), noise)[:REPLAN_STEPS, :3]
                .mean(0) - base)) for name in VARIANTS}
            rows.append({"step": step, "eef": state[:3].tolist(), "action": base.tolist(), "moves": moves})
            plan = list(real[:REPLAN_STEPS])
        obs, _, done, _ = env.step(np.asarray(plan.pop(0)).tolist())
        step += 1
    return {"episode": episode, "success": bool(done), "steps": step, "requests": rows}


def summarize(episodes: list[dict], shift: float) -> dict:
    """Mean move per variant over every request, and the state's (the six shifts together) against the cameras'."""
    rows = [r for e in episodes for r in e["requests"]]
    per = {name: float(np.mean([r["moves"][name] for r in rows])) for name in VARIANTS}
    state = float(np.mean([per[n] for n in per if n != "black images"]))
    return {"shift_m": shift, "requests": len(rows), "mean_move": per, "state_shift_move": state,
            "black_images_move": per["black images"], "state_to_images": state / max(per["black images"], 1e-9),
            "episodes": [{k: e[k] for k in ("episode", "success", "steps")} for e in episodes]}


def plot(episodes: list[dict], summary: dict, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 3.6))
    for e in episodes:
        steps = [r["step"] for r in e["requests"]]
        for name, style in (("black images", "k-"), ("y+", "C0-"), ("z+", "C1-"), ("x+", "C2-")):
            ax.plot(steps, [r["moves"][name] for r in e["requests"]], style, lw=1, alpha=0.8,
                    label=f"{name} (mean {summary['mean_move'][name]:.2f})" if e is episodes[0] else None)
    ax.set_xlabel("step of the episode")
    ax.set_ylabel("move of the mean position action")
    ax.set_title(f"{title}: state shifted {100 * summary['shift_m']:.0f} cm, or cameras black")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, required=True, help="the cofact-serve serving the LIBERO checkpoint")
    p.add_argument("--task", type=int, default=0, help="LIBERO-object task")
    p.add_argument("--episodes", default="2", help="benchmark initial states, comma-separated")
    p.add_argument("--shift", type=float, default=0.1, help="metres the end effector's position is shifted")
    p.add_argument("--seed", type=int, default=7, help="the run's seed (cofact-client libero's default)")
    p.add_argument("--max-steps", type=int, default=le.MAX_STEPS["object"])
    p.add_argument("--name", default=None, help="the checkpoint's name in the plot (default: the server's)")
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    from cofact_client.websocket_policy import WebsocketPolicy

    task = le.load_suite("object")[args.task]
    le.seed_globally()
    env = le.make_env(task)
    policy = WebsocketPolicy(host=args.host, port=args.port)
    checkpoint = str(policy.get_server_metadata().get("checkpoint", "?"))
    episodes = []
    for e in (int(x) for x in args.episodes.split(",")):
        episodes.append(probe_episode(policy, env, task, e, args.seed, args.shift, args.max_steps))
        print(f"task {args.task} state {e}: {'success' if episodes[-1]['success'] else 'failure'} after "
              f"{episodes[-1]['steps']} steps, {len(episodes[-1]['requests'])} requests probed", flush=True)
    env.close()
    summary = {"checkpoint": checkpoint, "task": args.task, **summarize(episodes, args.shift)}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "requests.json").write_text(json.dumps(episodes) + "\n")
    (args.out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    plot(episodes, summary, args.out / "state_probe.png", args.name or Path(checkpoint).name)
    print(f"state shifted {100 * args.shift:.0f} cm moves the position action {summary['state_shift_move']:.3f}, "
          f"black images {summary['black_images_move']:.3f} (ratio {summary['state_to_images']:.2f}; "
          f"{summary['requests']} requests)")


if __name__ == "__main__":
    main()
