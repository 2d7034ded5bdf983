"""Does CCR's premise hold at this scale? What the bias basis U_bias spans in the K/V features CCR intercepts.

CCR removes from the factual K/V the positive eigenspace of Cov(counterfactual) - Cov(factual) (the task masked),
assuming that space carries the visual prior: the confounder. Measured in process on the benchmark's scenes
(evaluation seed 7, aligned and conflict mixed so that which object is dominant and which is named are independent):

- per backbone layer and K/V, two linear probes on the factual features: one for the confounder (the colour of the
  dominant, larger object; on the image tokens' mean) and one for the named target (its colour; on the task tokens'
  mean); each a regularised linear discriminant, its two-fold cross-validated accuracy reported beside it;
- the share of each probe's unit direction w that lies in the sample's kept basis, ||U_bias^T w||^2, averaged over
  samples, beside what a random direction would give (kept directions / head_dim);
- the share of K/V energy the basis holds, ||F U|| / ||F|| over the valid tokens, and the number of kept directions;
- the action change per unit beta with CCR at that layer alone (mode none): the mean over the chunk of
  ||a(beta) - a(0)|| / beta at beta 0.15 and 1, and the share of samples whose chosen object changes at beta 1.

Each at the scaled footprint (top_k from ccr.default_ccr_top_k) and with every positive direction kept
(top_k = head_dim). Writes OUT/premise_NAME.json and prints a table.

    python bench/reach_ccr_premise.py --ckpt reach-plain --name plain --ckpt reach --name cofact --out docs/reach/sweep
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

SPLITS = ("aligned", "conflict")
BETAS = (0.15, 1.0)


def probe_direction(x: np.ndarray, y: np.ndarray, ridge: float = 1e-2) -> np.ndarray:
    """A regularised linear discriminant's unit direction: (S_within + ridge * mean eigenvalue * I)^-1 (mu1 - mu0)."""
    x0, x1 = x[~y], x[y]
    within = np.cov(np.concatenate([x0 - x0.mean(0), x1 - x1.mean(0)]).T)
    # + a floor: at layer 0 the task tokens' K/V are their embeddings' projections, the same within a class
    within = within + (ridge * np.trace(within) / len(within) + 1e-9) * np.eye(len(within))
    w = np.linalg.solve(within, x1.mean(0) - x0.mean(0))
    return w / max(np.linalg.norm(w), 1e-12)


def probe_accuracy(x: np.ndarray, y: np.ndarray, folds: int = 2, seed: int = 0) -> float:
    """Cross-validated accuracy of probe_direction with the midpoint of the projected class means as threshold."""
    order = np.random.default_rng(seed).permutation(len(x))
    right = 0
    for k in range(folds):
        test = order[k::folds]
        train = np.setdiff1d(order, test)
        w = probe_direction(x[train], y[train])
        p = x[train] @ w
        mid = (p[y[train]].mean() + p[~y[train]].mean()) / 2
        right += int(((x[test] @ w > mid) == y[test]).sum())
    return right / len(x)


def share_in_basis(w: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """||U^T w||^2 per sample, for a unit w [d] and bases [S, d, k] (orthonormal columns, unused ones zero)."""
    return np.einsum("sdk,d->sk", basis, w).__pow__(2).sum(-1)


def scenes(world, seed: int, per_split: int):
    from cofact_sim import reach_world as rw

    out = []
    for split in SPLITS:
        for e in range(per_split):
            rng = np.random.default_rng([seed, rw.EVAL_SPLITS.index(split), e])
            out.append((split, e, rw.sample_scene(world, split, rng)))
    return out


def measure(ckpt: str, per_split: int, seed: int, threads: int = 1) -> dict:
    import torch

    from cofact_lab.reach_probe import chosen_object, observation
    from cofact_server.model.checkpoints.loading import load_policy, resolve_checkpoint, training_record
    from cofact_server.model.engine.cofact_pi05 import CofactPI05
    from cofact_server.model.engine.counterfactual import prefix_with_counterfactual
    from cofact_server.model.engine.options import EngineOptions
    from cofact_server.model.method import ccr
    from cofact_server.model.method.ccr import CCRSettings
    from cofact_server.model.params import CofactParams
    from cofact_sim import reach_world as rw
    from cofact_sim.reach_env import request_seed

    torch.set_num_threads(threads)
    world = rw.WorldConfig(**rw.world_settings((training_record(resolve_checkpoint(ckpt)) or {}).get("world")))
    palette = list(rw.COLOURS)[: world.n_colours]
    sc = scenes(world, seed, per_split)
    confounder = np.array([s.objects[s.dominant].colour == palette[0] for _, _, s in sc])
    target = np.array([s.target_object.colour == palette[0] for _, _, s in sc])
    b = len(sc)
    # row buckets that hold the whole batch (each request a factual and a task-masked row)
    engine = CofactPI05(load_policy(ckpt, device="cpu"), EngineOptions().for_max_batch(2 * b))
    default = engine.ccr
    obs = [observation(s, world, engine, s.instruction) for _, _, s in sc]
    seeds = [request_seed(seed, split, e, 0) for split, e, _ in sc]

    with torch.no_grad():  # the factual and task-masked K/V of every layer, no CCR
        prepared = engine.prepare(obs, [CofactParams(mode="none", gamma=0.0, beta=1.0, seed=s) for s in seeds])
        if prepared.ready is not None:
            prepared.ready.wait(prepared)
        pad, cache = prefix_with_counterfactual(engine.model, prepared.images, prepared.image_masks, prepared.tokens,
                                                prepared.token_masks, prepared.task_masks, list(range(b)),
                                                engine.options.attention)
    n_lang = prepared.tokens.shape[1]
    p_len = pad.shape[1]
    image_tok = torch.zeros(b, p_len, dtype=torch.bool)
    image_tok[:, : p_len - n_lang] = pad[:b, : p_len - n_lang]
    task_tok = torch.zeros(b, p_len, dtype=torch.bool)
    task_tok[:, p_len - n_lang:] = prepared.task_masks.bool() & pad[:b, p_len - n_lang:]

    def token_mean(f: torch.Tensor, mask: torch.Tensor) -> np.ndarray:
        m = mask.float()[..., None]
        return ((f * m).sum(1) / m.sum(1).clamp_min(1)).numpy()

    def chunks(ccr_settings, beta: float) -> np.ndarray:
        engine.ccr = ccr_settings
        params = [CofactParams(mode="none", gamma=0.0, beta=beta, seed=s) for s in seeds]
        return np.asarray(engine.predict(obs, params))[..., :2]

    base = chunks(default, 0.0)
    base_pick = np.array([chosen_object(s, c, world) for (_, _, s), c in zip(sc, base)])
    head_dim = int(cache.layers[0].keys.shape[-1])
    rows = []
    for layer in range(len(cache.layers)):
        for top_k in sorted({default.top_k, head_dim}):
            row = {"layer": layer, "top_k": top_k}
            for kind, t in (("K", cache.layers[layer].keys), ("V", cache.layers[layer].values)):
                f, cf = t[:b, 0].float(), t[b:, 0].float()  # [S, P, d], one kv-head
                basis = ccr.counterfactual_bias_basis(f[:, None], cf[:, None], pad[:b], pad[b:], top_k=top_k,
                                                      eps=default.eps, eps_mode=default.eps_mode)[:, 0].numpy()
                kept = (np.abs(basis).sum(1) > 0).sum(-1)
                valid = pad[:b].float()[..., None].numpy()
                fv = f.numpy() * valid
                energy = np.linalg.norm(fv @ basis, axis=(1, 2)) / np.linalg.norm(fv, axis=(1, 2))
                x_conf, x_task = token_mean(f, image_tok), token_mean(f, task_tok)
                w_conf, w_task = probe_direction(x_conf, confounder), probe_direction(x_task, target)
                row[kind] = {
                    "kept_directions": float(kept.mean()), "energy_in_basis": float(energy.mean()),
                    "random_direction_share": float((kept / head_dim).mean()),
                    "confounder_probe_accuracy": probe_accuracy(x_conf, confounder),
                    "confounder_share_in_basis": float(share_in_basis(w_conf, basis).mean()),
                    "target_probe_accuracy": probe_accuracy(x_task, target),
                    "target_share_in_basis": float(share_in_basis(w_task, basis).mean()),
                }
            settings = CCRSettings((layer,), top_k, default.eps, default.eps_mode, default.placement, default.solver)
            for beta in BETAS:
                moved = chunks(settings, beta)
                row[f"action_change_per_beta_{beta:g}"] = float(np.linalg.norm(moved - base, axis=-1).mean() / beta)
                if beta == 1.0:
                    picks = np.array([chosen_object(s, c, world) for (_, _, s), c in zip(sc, moved)])
                    row["picks_changed_at_beta_1"] = float((picks != base_pick).mean())
            rows.append(row)
            print(line(row), flush=True)
    engine.ccr = default
    return {"checkpoint": ckpt, "seed": seed, "scenes": {s: per_split for s in SPLITS}, "head_dim": head_dim,
            "default_layers": list(default.layers), "default_top_k": default.top_k, "eps": default.eps,
            "eps_mode": default.eps_mode, "placement": default.placement,
            "labels_agree": float((confounder == target).mean()), "rows": rows}


def line(row: dict) -> str:
    def part(k: str) -> str:
        r = row[k]
        return (f"{k}: kept {r['kept_directions']:.2f} energy {100 * r['energy_in_basis']:.1f}% "
                f"conf {100 * r['confounder_probe_accuracy']:.0f}%/{100 * r['confounder_share_in_basis']:.1f}% "
                f"target {100 * r['target_probe_accuracy']:.0f}%/{100 * r['target_share_in_basis']:.1f}% "
                f"(random {100 * r['random_direction_share']:.1f}%)")

    kv = "  ".join(part(k) for k in ("K", "V"))
    return (f"layer {row['layer']} top_k {row['top_k']:>2}  {kv}  action/beta {row['action_change_per_beta_1']:.4f} "
            f"picks changed {100 * row['picks_changed_at_beta_1']:.1f}%")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ckpt", action="append", required=True)
    p.add_argument("--name", action="append", required=True, help="one per --ckpt: OUT/premise_NAME.json")
    p.add_argument("--scenes", type=int, default=100, help="scenes per split (aligned and conflict)")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default="docs/reach/sweep")
    args = p.parse_args(argv)
    if len(args.name) != len(args.ckpt):
        p.error("give one --name per --ckpt")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for ckpt, name in zip(args.ckpt, args.name):
        print(f"{name} ({ckpt}):", flush=True)
        result = measure(ckpt, args.scenes, args.seed, args.threads)
        (out / f"premise_{name}.json").write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
