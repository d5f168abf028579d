"""Procedures: plain training is the paper's; restarts, keep-best and distillation choose as documented."""

from __future__ import annotations

import gymnasium as gym
import pytest

import cqi
from cqi.core.seeding import KEEP_BEST, env_seed
from cqi.envs.making import EnvChoice
from cqi.tailor.procedure import Procedure, restart_seed, run_procedure
from cqi.training.keep_best import KeepBest

ENV = "cqi/RobotNavA-v0"
PARAMS = dict(alpha=0.05, split_threshold_max=1.0)


def paper_run(seed: int, steps: int, **params) -> cqi.CQI:
    env = gym.make(ENV)
    agent = cqi.CQI(env.observation_space, env.action_space, seed=seed, **params)
    return agent.learn(env, steps, epsilon=cqi.LinearSchedule(1.0, 0.05, steps // 5))


def test_a_plain_procedure_is_one_learn_call():
    p = Procedure(steps=30_000, epsilon_duration=6_000)
    assert p.plain
    out = run_procedure(p, EnvChoice(ENV), PARAMS, seed=4)
    assert out.policy == paper_run(4, 30_000, **PARAMS).policy
    assert "procedure" not in out.policy.metadata and len(out.learners) == 1


def test_train_uses_the_preset_and_scales_its_schedule():
    out = cqi.train(ENV, seed=2, steps=30_000)
    assert out.preset.name == ENV
    assert out.policy == paper_run(2, 30_000).policy  # paper settings; exploration over 20 % of 30,000


def test_restarts_take_derived_seeds_and_the_best_final_tree_wins():
    p = Procedure(steps=20_000, epsilon_duration=4_000, restarts=3, select_steps=3_000)
    out = run_procedure(p, EnvChoice(ENV), PARAMS, seed=7)
    assert [a.seed for a in out.learners] == [7, restart_seed(7, 1), restart_seed(7, 2)]
    assert len(set(a.seed for a in out.learners)) == 3
    assert [c[:2] for c in out.checks] == [(0, 20_000), (1, 20_000), (2, 20_000)]  # final trees only
    best = max(range(3), key=lambda k: (out.checks[k][2], -out.checks[k][3], -k))
    assert out.chosen["restart"] == best
    assert out.policy == out.learners[best].policy.simplify()  # (equality ignores the metadata)
    judge = KeepBest(gym.make(ENV, max_episode_steps=1_000), steps=3_000, seed=env_seed(7, KEEP_BEST))
    assert judge.judge(out.policy) == out.checks[best][2]
    record = out.policy.metadata["procedure"]
    assert record["restarts"] == 3 and record["seed"] == 7 and record["restart"] == best


def test_judgements_explore_at_select_epsilon():
    p = Procedure(steps=20_000, epsilon_duration=4_000, restarts=2, select_steps=3_000, select_epsilon=0.3)
    out = run_procedure(p, EnvChoice(ENV), PARAMS, seed=5)
    for k, learner in enumerate(out.learners):
        tree = learner.policy.simplify()
        explored = cqi.evaluate(
            tree, gym.make(ENV, max_episode_steps=1_000), steps=3_000, epsilon=0.3, seed=env_seed(5, KEEP_BEST)
        )
        assert out.checks[k][2] == explored.mean_episode_reward
    judge_env = gym.make(ENV, max_episode_steps=1_000)
    greedy = cqi.evaluate(tree, judge_env, steps=3_000, epsilon=0.0, seed=env_seed(5, KEEP_BEST))
    assert greedy.mean_episode_reward != out.checks[-1][2]


def test_keep_best_returns_the_best_tree_seen_and_is_deterministic():
    p = Procedure(steps=100_000, epsilon_duration=20_000, keep_best=True, select_steps=3_000)
    a = run_procedure(p, EnvChoice(ENV), PARAMS, seed=1)
    b = run_procedure(p, EnvChoice(ENV), PARAMS, seed=1)
    assert a.policy == b.policy and a.checks == b.checks
    assert len(a.checks) >= 3  # one per chunk of 32,768 steps, and the end
    best = max(a.checks, key=lambda c: (c[2], -c[3]))
    assert a.chosen["select_reward"] == best[2] and a.policy.n_nodes == best[3]


def test_distillation_keeps_within_its_budget():
    p = Procedure(steps=60_000, epsilon_duration=12_000, keep_best=True, select_steps=3_000, distill_leaves=2)
    out = run_procedure(p, EnvChoice(ENV), PARAMS, seed=3)
    assert out.policy.n_nodes <= 3
    assert out.distillation is not None and out.distillation.policy.n_nodes <= 3
    assert "distilled" in out.chosen


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [("restarts", 0, r"restarts must be a whole number in \[1, 100\]"), ("algo", "dqn", "algo must be one of"),
     ("distill_leaves", -1, "distill_leaves must be"), ("epsilon_end", 2.0, "epsilon_end must be a probability"),
     ("select_epsilon", -0.1, "select_epsilon must be a probability")],
)  # fmt: skip
def test_bad_procedures_are_refused(field, value, message):
    with pytest.raises(ValueError, match=message):
        Procedure(**{field: value})


def test_judges_cut_episodes_of_environments_without_a_limit():
    """RobotNav has no episode limit: a judge's greedy episode that loops is cut at 1,000 steps
    (and counts), while an environment's own limit or a given one is kept."""
    from cqi.tailor.procedure import JUDGE_CAP, judge_limit

    assert JUDGE_CAP == 1_000
    assert judge_limit(EnvChoice("cqi/RobotNav-v0"), 0) == 1_000
    assert judge_limit(EnvChoice("cqi/RobotNav-v0"), 50) == 50
    assert judge_limit(EnvChoice("CartPole-v1"), 0) == 0  # its own 500
    assert judge_limit(EnvChoice("cqi/RobotNav-v0", max_episode_steps=300), 0) == 0  # recorded: kept
    env = EnvChoice("cqi/RobotNav-v0").make(judge_limit(EnvChoice("cqi/RobotNav-v0"), 0))
    assert env.spec.max_episode_steps == 1_000


def test_the_environments_a_procedure_makes_are_closed(monkeypatch):
    made = []
    original = EnvChoice.make

    def make(self, *args, **kwargs):
        env = original(self, *args, **kwargs)
        closed = []
        made.append(closed)
        real_close = env.close
        env.close = lambda: (closed.append(True), real_close())
        return env

    monkeypatch.setattr(EnvChoice, "make", make)
    p = Procedure(steps=10_000, epsilon_duration=2_000, restarts=2, select_steps=2_000, distill_leaves=2)
    run_procedure(p, EnvChoice(ENV), PARAMS, seed=0)
    # the judge, the probe of whether restarts train apart, two trainings, distillation
    assert len(made) == 5 and all(closed == [True] for closed in made)


def test_a_tree_kept_within_the_budget_records_where_it_was_seen(monkeypatch):
    """When the best tree seen within the size budget beats the refit, the record names that
    tree's restart and step (not the overall best's)."""
    import dataclasses

    import cqi.tailor.procedure as procedure

    real = procedure.distill

    def poor_student(policy, env, **kwargs):
        d = real(policy, env, **kwargs)
        return dataclasses.replace(d, policy=d.policy.with_leaf(0, "toward"))  # walks into the hole

    monkeypatch.setattr(procedure, "distill", poor_student)
    p = Procedure(steps=100_000, epsilon_duration=20_000, keep_best=True, select_steps=3_000, distill_leaves=4)
    out = run_procedure(p, EnvChoice(ENV), PARAMS, seed=1)
    assert out.chosen["within_budget"] and not out.chosen["distilled"]
    seen = [c for c in out.checks if (c[0], c[1]) == (out.chosen["restart"], out.chosen["step"])]
    assert len(seen) == 1 and seen[0][3] == out.policy.n_nodes <= 7 and seen[0][2] == out.chosen["select_reward"]


def test_restarts_trained_apart_give_what_one_after_the_other_gives():
    """Restarts in worker processes, each with a copy of the judge and of the episode log, taken in
    afterwards in restart order: the same tree, checks, choice and log as serial training."""
    from cqi.training.callbacks import EpisodeLog

    p = Procedure(steps=20_000, epsilon_duration=4_000, restarts=3, keep_best=True, select_steps=2_000,
                  distill_leaves=2)  # fmt: skip
    logs = EpisodeLog(), EpisodeLog()
    serial = run_procedure(p, EnvChoice(ENV), PARAMS, seed=9, workers=1, callback=logs[0])
    apart = run_procedure(p, EnvChoice(ENV), PARAMS, seed=9, workers=2, callback=logs[1])
    assert serial.policy.to_dict() == apart.policy.to_dict()
    assert serial.checks == apart.checks and serial.chosen == apart.chosen
    assert [a.policy for a in serial.learners] == [a.policy for a in apart.learners]
    assert logs[0] == logs[1] and len(logs[0].rewards) > 0


def test_a_callback_that_cannot_be_copied_keeps_the_restarts_together():
    seen = []

    class Watcher(cqi.Callback):
        def on_training_start(self, agent, total_timesteps):
            seen.append(agent.seed)

    p = Procedure(steps=5_000, epsilon_duration=1_000, restarts=2, select_steps=1_000)
    run_procedure(p, EnvChoice(ENV), PARAMS, seed=1, workers=2, callback=Watcher())
    assert seen == [1, restart_seed(1, 1)]  # it watched both restarts itself, in this process


def test_a_script_without_a_main_guard_can_start_workers(tmp_path):
    """Spawned workers import the parent's script to find what they are sent; cqi's workers run
    cqi's own functions, so a script calling it at top level (no ``if __name__ == "__main__":``)
    is hidden from them and does not run again in each (Python would refuse to start them)."""
    import subprocess
    import sys

    script = tmp_path / "unguarded.py"
    script.write_text(
        "import operator\n"
        "from cqi.core.processes import run_jobs\n"
        "print(run_jobs(operator.add, [(1, 2), (3, 4), (5, 6)], workers=2))\n"
    )
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip() == "[3, 7, 11]" and "bootstrapping" not in done.stderr
