"""Does VIPER's state weighting pay? Learnt trees (teachers with Q values in their leaves) are
distilled into smaller ones with ``weights="viper"`` and ``weights="uniform"``, no polish
(imitation alone), distillation seeds 0-4; each student's return on 100 fresh greedy episodes.

Teachers: one learner of the derived settings (training seed 900, no restarts, no distillation,
no refinement), its final tree (``--teacher final``) or the best tree keep-best saw
(``--teacher best``).

    python benchmarks/distill_weights.py [--teacher final|best] [--leaves 4] [--envs CartPole-v1 ...]
"""

from __future__ import annotations

import argparse
import json
import statistics

import gymnasium as gym

import cqi
from cqi.training.judge import Judge


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--teacher", choices=["final", "best"], default="final")
    parser.add_argument("--leaves", type=int, default=4)
    parser.add_argument("--envs", nargs="+", default=["CartPole-v1", "Acrobot-v1", "MountainCar-v0"])
    args = parser.parse_args()
    for env_id in args.envs:
        env = gym.make(env_id)
        keep = args.teacher == "best"
        teacher = cqi.train(env_id, preset="derived", seed=900, restarts=1, keep_best=keep, distill_leaves=0,
                            refine_nodes=0, workers=1).policy  # fmt: skip
        judge = Judge(gym.make(env_id), range(20_000_000, 20_000_100), workers=1)
        scores: dict[str, list[float]] = {"viper": [], "uniform": []}
        for seed in range(5):
            for weights, got in scores.items():
                student = cqi.distill(teacher, env, max_leaves=args.leaves, weights=weights, polish=0, seed=seed)
                got.append(float(judge.means([student.policy])[0]))
        summary = {w: dict(mean=statistics.mean(v), worst=min(v), runs=v) for w, v in scores.items()}
        teacher_return = float(judge.means([teacher])[0])
        print(json.dumps(dict(env=env_id, teacher_nodes=teacher.n_nodes, teacher=teacher_return, **summary)))


if __name__ == "__main__":
    main()
