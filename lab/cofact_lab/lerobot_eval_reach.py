"""lerobot-eval's success on the reach world against cofact-client reach's, on the same episodes.

Both meet the same scenes: episode e of the split is drawn from (scene seed 7, split, e) by cofact-client reach
(`--seed 7`) and by lerobot_env_cofact_reach (`--env.scene_seed=7`, lerobot-eval `--seed=0`: its reset seed is the
episode index). Both execute 5 actions of each 10-action chunk (`--replan-steps 5` / `--policy.n_action_steps=5`).
The action noise differs: cofact-client seeds each request from (seed, split, episode, step); lerobot-eval draws it
from torch's generator seeded once. So the two rates estimate the same success probability, paired by scene.

    python bench/bench_lerobot_eval_reach.py --episodes 50 --mode opg+ccr

--mode names the intervention (cofact_client.vocabulary), --gamma/--beta its strengths; both tools get the same
mode, gamma and beta (cofact-client as the resolved values, lerobot-eval as the name and its strengths).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from cofact_client.paired_stats import paired_difference, wilson  # noqa: E402
from cofact_lab.reach_benchmark import reach_records
from cofact_server.serving.launch import start_server  # noqa: E402

SCENE_SEED, REPLAN = 7, 5


def cofact_client_outcomes(ckpt: str, split: str, episodes: int, mode: str, gamma: float, beta: float,
                           out: Path) -> dict[int, bool]:
    server = start_server("--ckpt", ckpt, "--device", "cpu", "--threads", "1", grpc=False,
                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        server.wait_ready(timeout_s=600)
        records = reach_records(server.port, out, split, episodes,
                                ["--mode", mode, "--gamma", str(gamma), "--beta", str(beta), "--seed", str(SCENE_SEED),
                                 "--replan-steps", str(REPLAN)])
    finally:
        server.stop()
    return {int(r["episode"]): bool(r["success"]) for r in records}


def lerobot_eval_outcomes(ckpt_dir: str, split: str, episodes: int, name: str, gamma: float, beta: float,
                          out: Path) -> dict[int, bool]:
    cmd = ["lerobot-eval", "--env.type=cofact_reach", f"--env.split={split}", f"--env.scene_seed={SCENE_SEED}",
           f"--policy.path={ckpt_dir}", f"--policy.cofact_mode={name}", f"--policy.cofact_gamma={gamma}",
           f"--policy.cofact_beta={beta}", "--policy.device=cpu", f"--policy.n_action_steps={REPLAN}",
           "--eval.batch_size=1", f"--eval.n_episodes={episodes}", "--seed=0", f"--output_dir={out}"]
    subprocess.run([str(Path(sys.executable).parent / cmd[0]), *cmd[1:]], check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    info = json.loads((out / "eval_info.json").read_text())
    per_episode = info["per_task"][0]["metrics"]["successes"]
    return dict(enumerate(map(bool, per_episode)))


def main() -> None:
    from cofact_server.model.checkpoints.loading import resolve_checkpoint

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--ckpt", default="reach")
    p.add_argument("--split", default="conflict")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--mode", default="opg+ccr", help="the intervention: none, ccr, opg, opg+ccr, cfg, add, sub")
    p.add_argument("--gamma", type=float, default=None, help="its guidance scale (default: the intervention's)")
    p.add_argument("--beta", type=float, default=None, help="its CCR strength (default: the intervention's)")
    p.add_argument("--out", type=Path, default=Path("bench/results/lerobot_eval_reach.json"))
    args = p.parse_args()
    from cofact_client.vocabulary import intervention_params, uses

    given = [k for k in ("gamma", "beta") if getattr(args, k) is not None and k not in uses(args.mode)]
    if given:
        p.error(f"--mode {args.mode} has no {' or '.join(given)} to set")
    params = intervention_params(args.mode, args.gamma, args.beta)
    mode, args.gamma, args.beta = params["mode"], params["gamma"], params["beta"]
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    ckpt_dir = str(resolve_checkpoint(args.ckpt))
    with tempfile.TemporaryDirectory() as tmp:
        t = time.time()
        client = cofact_client_outcomes(args.ckpt, args.split, args.episodes, mode, args.gamma, args.beta,
                                        Path(tmp) / "client")
        print(f"cofact-client reach: {args.episodes} episodes in {time.time() - t:.0f} s", flush=True)
        t = time.time()
        lerobot = lerobot_eval_outcomes(ckpt_dir, args.split, args.episodes, args.mode, args.gamma, args.beta,
                                        Path(tmp) / "lerobot")
        print(f"lerobot-eval: {args.episodes} episodes in {time.time() - t:.0f} s", flush=True)
    result = {"ckpt": args.ckpt, "split": args.split, "mode": args.mode, "gamma": args.gamma, "beta": args.beta,
              "episodes": args.episodes, "scene_seed": SCENE_SEED, "replan": REPLAN}
    for name, outcomes in (("cofact_client", client), ("lerobot_eval", lerobot)):
        k, n = sum(outcomes.values()), len(outcomes)
        result[name] = {"successes": k, "success": k / n, "ci95": list(wilson(k, n))}
        lo, hi = wilson(k, n)
        print(f"{name:14s} {k}/{n} = {100 * k / n:.1f}% [{100 * lo:.0f}, {100 * hi:.0f}]")
    d = paired_difference(client, lerobot)
    result["paired"] = {"difference": d.difference, "ci95": list(d.ci95), "only_cofact_client": d.only_a,
                        "only_lerobot_eval": d.only_b, "p_value": d.p_value}
    print(f"lerobot-eval - cofact-client: {100 * d.difference:+.1f} points [{100 * d.ci95[0]:+.0f}, "
          f"{100 * d.ci95[1]:+.0f}] (paired by scene; only cofact-client {d.only_a}, only lerobot-eval {d.only_b}, "
          f"p = {d.p_value:.2f})")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
