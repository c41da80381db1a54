"""Per seed: how far θ's geometry follows the family's parameter, and how much of ψ's gradient
the task-bisimulation term supplies. Reads runs of `experiments/theta_bisim.sh`; writes
experiments/results/theta_<env>/table.md and copies the raw files there.

    rank correlation  Spearman ρ between the pairwise ‖θ_i − θ_j‖ of the training members (own ψ,
                      last evaluation's `theta`) and their parameter distances |v_i − v_j|
                      (4 members: 6 pairs)
    bisim share       ‖α_ψ ∇_ψ L_bisim‖ / (‖α_ψ ∇_ψ L_bisim‖ + ‖∇_ψ L_fit‖), averaged over the
                      updates of each chunk (`psi_grad_share_bisim` in metrics.jsonl); first and
                      last chunk with updates

Usage: python experiments/report_theta.py runs/theta_cheetah_run_v0"""

import itertools
import json
import os
import shutil
import sys

import numpy as np

ALGOS = ("hipbmdp", "hipbmdp_nobisim")


def ranks(x: np.ndarray) -> np.ndarray:
    order = np.argsort(x, kind="stable")
    out = np.empty(len(x))
    out[order] = np.arange(len(x))
    for value in np.unique(x):          # ties share their mean rank
        tie = x == value
        out[tie] = out[tie].mean()
    return out


def spearman(x, y) -> float:
    rx, ry = ranks(np.asarray(x, float)), ranks(np.asarray(y, float))
    rx, ry = rx - rx.mean(), ry - ry.mean()
    return float((rx * ry).sum() / np.sqrt((rx ** 2).sum() * (ry ** 2).sum()))


def theta_correlations(theta_per_seed, values, members) -> list[float]:
    pairs = list(itertools.combinations(members, 2))
    out = []
    for theta in np.asarray(theta_per_seed):                              # [8, θ]
        dist = [np.linalg.norm(theta[i] - theta[j]) for i, j in pairs]
        out.append(spearman(dist, [abs(values[i] - values[j]) for i, j in pairs]))
    return out


def main(root: str) -> None:
    import envs
    import hipjax
    from hipjax.agents import hipbmdp

    env = os.path.basename(os.path.normpath(root)).removeprefix("theta_")
    values = envs.families.get(env).values
    out = os.path.join("experiments", "results", f"theta_{env}")
    os.makedirs(out, exist_ok=True)
    lines = [f"# {env}: θ against the parameter, and the bisimulation term's share of ψ's gradient", "",
             "| method | α_ψ | loop steps | seed | ρ(‖θ_i−θ_j‖, abs(v_i−v_j)) | bisim share, first → last chunk | bisim loss, last chunk | train return |",
             "|---|---|---|---|---|---|---|---|"]
    for algo in ALGOS:
        run = os.path.join(root, algo)
        if not os.path.exists(os.path.join(run, "eval.jsonl")):
            continue
        config = json.load(open(os.path.join(run, "config.json")))
        last = [json.loads(line) for line in open(os.path.join(run, "eval.jsonl"))][-1]
        chunks = [json.loads(line) for line in open(os.path.join(run, "metrics.jsonl"))]
        # Chunks with updates (warm-up chunks report no gradient: None).
        per_seed = [c for c in chunks if None not in c.get("per_seed", {}).get("psi_grad_share_bisim", [None])]
        rho = theta_correlations(last["theta"], values, last["members_by_split"]["train"])
        alpha = hipbmdp.alpha_psi(hipjax.Config.from_dict(config))
        for seed, r in enumerate(rho):
            first, final = per_seed[0]["per_seed"], per_seed[-1]["per_seed"]
            lines.append(f"| {algo} | {alpha} | {last['step']} | {seed} | {r:+.2f} | "
                         f"{first['psi_grad_share_bisim'][seed]:.3f} → {final['psi_grad_share_bisim'][seed]:.3f} | "
                         f"{final['bisim_loss'][seed]:.4f} | {last['split']['train']['per_seed'][seed]:.1f} |")
        dest = os.path.join(out, algo)
        os.makedirs(dest, exist_ok=True)
        for name in ("config.json", "eval.jsonl", "metrics.jsonl", "timings.json", "parameters.json"):
            if os.path.exists(os.path.join(run, name)):
                shutil.copy(os.path.join(run, name), dest)
    text = "\n".join(lines) + "\n"
    with open(os.path.join(out, "table.md"), "w") as f:
        f.write(text)
    print(text)


if __name__ == "__main__":
    main(sys.argv[1])
