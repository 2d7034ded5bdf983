"""Why output-level guidance recovers so little: what OPG has to work with, measured in process on conflict episodes.

Each conflict episode (evaluation seed 7, the benchmark's scenes and per-request noise seeds) is rolled out closed loop
with no intervention (chunks of 10, replanned every 5, as `cofact-client reach` runs it). At every request the same
observation and noise are also run with OPG at gamma 2, 5 and 10, with the colour word swapped for the dominant
object's, and with the instruction removed (the counterfactual branch alone), and at every denoising step of the
unguided chunk the velocities are recorded:

- ||v_perp|| / ||v_cond||: the share of the factual velocity orthogonal to the counterfactual one, all OPG can scale;
- the angle between v_cond and v_uncond;
- where each chunk ends: on the named target, on the dominant object (the nearest object to its last position).

Episodes are split by whether they succeed without an intervention. A failing episode whose factual branch still
carries the named target would end on it at a larger gamma, and its chunk would move with the colour word; one that
has lost it ends on the dominant object whatever gamma and whatever word.

    python bench/reach_diagnosis.py --ckpt reach --name cofact --episodes 100 --out docs/reach/diagnosis/size_s0
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

GAMMAS = (0.0, 2.0, 5.0, 10.0)
REPLAN = 5
# the order ReachEnvironment.reset seeds its scenes by, so episode e here is the benchmark's episode e
SCENE_SPLITS = ("aligned", "conflict", "ood", "paraphrase")


class VelocityRecorder:
    """Wraps the Euler loop's velocity function and keeps every call's output (rows x horizon x action dims)."""

    def __init__(self, velocity):
        self.velocity, self.calls = velocity, []

    def __call__(self, x, step, static):
        v = self.velocity(x, step, static)
        self.calls.append(v.detach().float().clone())
        return v


def velocity_stats(calls, uncond_row: list[int], rows: list[int], action_dim: int) -> tuple[np.ndarray, np.ndarray]:
    """Per request row and denoising step: ||v_perp|| / ||v_cond|| and the angle (degrees) between v_cond and
    v_uncond, over the horizon x real action dims (what OPG's projection runs over)."""
    import torch

    from cofact_server.model.method.guidance import orthogonal_component

    ratio = np.zeros((len(rows), len(calls)))
    angle = np.zeros((len(rows), len(calls)))
    for k, v in enumerate(calls):
        vc, vu = v[rows], v[uncond_row]
        perp = orthogonal_component(vc, vu, action_dim)[..., :action_dim].flatten(1)
        c, u = vc[..., :action_dim].flatten(1), vu[..., :action_dim].flatten(1)
        ratio[:, k] = (perp.norm(dim=1) / c.norm(dim=1).clamp_min(1e-12)).numpy()
        cos = (c * u).sum(1) / (c.norm(dim=1) * u.norm(dim=1)).clamp_min(1e-12)
        angle[:, k] = torch.rad2deg(torch.arccos(cos.clamp(-1, 1))).numpy()
    return ratio, angle


def diagnose(ckpt: str, episodes: int, seed: int, threads: int = 1, batch_episodes: int = 25) -> dict:
    import torch

    from cofact_lab.reach_probe import chosen_object, observation, swapped_instruction
    from cofact_server.model.checkpoints.loading import load_policy, resolve_checkpoint, training_record
    from cofact_server.model.engine.cofact_pi05 import CofactPI05
    from cofact_server.model.engine.options import EngineOptions
    from cofact_server.model.params import CofactParams
    from cofact_sim import reach_world as rw
    from cofact_sim.reach_env import request_seed

    torch.set_num_threads(threads)
    world = rw.WorldConfig(**rw.world_settings((training_record(resolve_checkpoint(ckpt)) or {}).get("world")))
    split = "conflict"
    # variants per request: OPG at each gamma (gamma 0 = no intervention), the swapped word, the instruction removed
    variants = [("opg", g, "own") for g in GAMMAS] + [("opg", 0.0, "swapped"), ("cfg", 0.0, "own")]
    # row buckets that hold a whole batch of episodes x variants (every request guided: two rows each)
    options = EngineOptions().for_max_batch(batch_episodes * len(variants))
    engine = CofactPI05(load_policy(ckpt, device="cpu"), options)
    recorder = VelocityRecorder(engine.euler.velocity)
    engine.euler.velocity = recorder
    out = []
    for start in range(0, episodes, batch_episodes):
        eps = list(range(start, min(episodes, start + batch_episodes)))
        scenes = [rw.sample_scene(world, split, np.random.default_rng([seed, SCENE_SPLITS.index(split), e]))
                  for e in eps]
        per = [{"episode": e, "requests": []} for e in eps]
        step = 0
        while step < world.max_steps:
            obs, params = [], []
            for e, sc in zip(eps, scenes):
                s = request_seed(seed, split, e, step)
                for mode, gamma, word in variants:
                    text = sc.instruction if word == "own" else swapped_instruction(sc)
                    obs.append(observation(sc, world, engine, text))
                    params.append(CofactParams(mode=mode, gamma=gamma, beta=0.0, seed=s))
            recorder.calls.clear()
            prepared = engine.prepare(obs, params)
            chunks = engine.run_prepared(prepared)
            plan = prepared.plan
            rows = [j * len(variants) for j in range(len(eps))]  # the gamma-0 (unguided) row of each episode
            uncond = plan.uncond.tolist()
            ratio, angle = velocity_stats(recorder.calls, [uncond[r] for r in rows], rows, engine.action_dim)
            for j, sc in enumerate(scenes):
                base = j * len(variants)
                picks = {f"{m}:{g:g}:{w}": chosen_object(sc, chunks[base + i], world)
                         for i, (m, g, w) in enumerate(variants)}
                ends = {f"opg:{g:g}": float(np.linalg.norm(np.asarray(chunks[base + i])[-1, :2]
                                                         - sc.target_object.position))
                        for i, (m, g, w) in enumerate(variants) if (m, w) == ("opg", "own")}
                per[j]["requests"].append({
                    "step": step, "target": int(sc.target), "dominant": int(sc.dominant),
                    "on_target": {f"{g:g}": picks[f"opg:{g:g}:own"] == sc.target for g in GAMMAS},
                    "swap_changes_pick": picks["opg:0:swapped"] != picks["opg:0:own"],
                    "uncond_on_dominant": picks["cfg:0:own"] == sc.dominant,
                    "end_to_target": ends,
                    "perp_ratio": ratio[j].tolist(), "angle_deg": angle[j].tolist()})
                actions = np.asarray(chunks[base])  # the unguided chunk drives the episode
                for a in actions[:REPLAN]:
                    rw.step(sc, a, world)
            step += REPLAN
        for j, sc in enumerate(scenes):
            per[j]["success"] = bool(rw.success(sc, world))
        out += per
        print(f"  {len(out)}/{episodes} episodes", flush=True)
    return {"checkpoint": ckpt, "world": world.confounder, "seed": seed, "episodes": out, "gammas": list(GAMMAS)}


def summarise(diag: dict) -> dict:
    """Per outcome of the unguided episode (fail / succeed): means over requests (first request and all)."""
    groups = {"fail": [e for e in diag["episodes"] if not e["success"]],
              "succeed": [e for e in diag["episodes"] if e["success"]]}
    n = len(diag["episodes"])
    summary = {"episodes": n, "success_none": len(groups["succeed"]) / max(1, n)}
    for name, eps in groups.items():
        g = {"episodes": len(eps)}
        for which, reqs in (("first", [e["requests"][0] for e in eps]),
                            ("all", [r for e in eps for r in e["requests"]])):
            if not reqs:
                continue
            ratio = np.array([r["perp_ratio"] for r in reqs])
            angle = np.array([r["angle_deg"] for r in reqs])
            g[which] = {
                "requests": len(reqs),
                "perp_ratio_per_step": ratio.mean(0).round(4).tolist(),
                "perp_ratio_mean": float(ratio.mean()),
                "angle_deg_per_step": angle.mean(0).round(2).tolist(),
                "angle_deg_mean": float(angle.mean()),
                "on_target": {f"{gm:g}": float(np.mean([r["on_target"][f"{gm:g}"] for r in reqs])) for gm in GAMMAS},
                "end_to_target": {f"{gm:g}": float(np.mean([r["end_to_target"][f"opg:{gm:g}"] for r in reqs]))
                                  for gm in GAMMAS},
                "swap_changes_pick": float(np.mean([r["swap_changes_pick"] for r in reqs])),
                "uncond_on_dominant": float(np.mean([r["uncond_on_dominant"] for r in reqs])),
            }
        summary[name] = g
    return summary


def plot(summaries: dict[str, dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(12, 3.4))
    for label, s in summaries.items():
        for outcome, ls in (("fail", "-"), ("succeed", "--")):
            first = s.get(outcome, {}).get("first")
            if not first:
                continue
            tag = f"{label}, {outcome}s ({s[outcome]['episodes']})"
            axes[0].plot(first["perp_ratio_per_step"], ls, marker="o", ms=3, label=tag)
            axes[1].plot(first["angle_deg_per_step"], ls, marker="o", ms=3, label=tag)
            axes[2].plot(GAMMAS, [100 * first["on_target"][f"{g:g}"] for g in GAMMAS], ls, marker="o", label=tag)
    axes[0].set(xlabel="denoising step", ylabel="||v_perp|| / ||v_cond||", title="first request, no intervention")
    axes[1].set(xlabel="denoising step", ylabel="angle(v_cond, v_uncond) (deg)", title="first request")
    axes[2].set(xlabel="gamma (OPG)", ylabel="chunk ends on the named target (%)", title="first request")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[2].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ckpt", action="append", required=True, help="checkpoint (repeatable, with --name each)")
    p.add_argument("--name", action="append", required=True)
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=7, help="the benchmark's evaluation seed")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", type=Path, required=True, help="writes diagnosis.json, NAME_episodes.json, diagnosis.png")
    args = p.parse_args(argv)
    if len(args.ckpt) != len(args.name):
        p.error("give one --name per --ckpt")
    args.out.mkdir(parents=True, exist_ok=True)
    f = args.out / "diagnosis.json"
    summaries = json.loads(f.read_text()) if f.is_file() else {}
    for ckpt, name in zip(args.ckpt, args.name):
        t0 = time.perf_counter()
        print(f"{name}: {ckpt}, {args.episodes} conflict episodes", flush=True)
        diag = diagnose(ckpt, args.episodes, args.seed, args.threads)
        (args.out / f"{name}_episodes.json").write_text(json.dumps(diag) + "\n")
        summaries[name] = {"checkpoint": ckpt, "seed": args.seed, **summarise(diag),
                           "wall_s": round(time.perf_counter() - t0, 1)}
        f.write_text(json.dumps(summaries, indent=1) + "\n")
        s = summaries[name]
        for outcome in ("fail", "succeed"):
            first = s.get(outcome, {}).get("first")
            if first:
                print(f"  {outcome} ({s[outcome]['episodes']}): perp/cond {first['perp_ratio_mean']:.3f}, "
                      f"angle {first['angle_deg_mean']:.1f} deg, on target at gamma "
                      + ", ".join(f"{g}: {100 * v:.0f}%" for g, v in first["on_target"].items())
                      + f", word swap changes the pick {100 * first['swap_changes_pick']:.0f}%", flush=True)
    plot(summaries, args.out / "diagnosis.png")
    print(f"wrote {f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
