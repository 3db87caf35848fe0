"""Where a policy fails a first subtask: on the way, or at the place where the task is done?

For the first subtask of each chain, the expert plays it from the same reset (its path, as the demonstrations record
it), then the policy does. "Reached" means the policy's grasp point came within REACH_M of the expert's lowest point
of the subtask, which is where the expert presses, grasps, hooks or pushes. Per category: done, reached but not done,
never reached, and the median closest approach.

    python tools/phases.py --policy baseline --chains 100 --validation   # the GR-1 baseline on validation chains
    python tools/phases.py --policy dtp --chains 100 --validation
"""
import argparse
import collections
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import diagnose  # noqa: E402  (tools/, this file's own folder)
import evaluate  # noqa: E402
import sim  # noqa: E402

REACH_M = 0.02  # within 2 cm of where the expert acts: about one pixel of the static camera


class Tracked:
    """An agent that also records the grasp point's world xyz before each action."""

    def __init__(self, agent, env):
        self.agent, self.env = agent, env

    def reset(self, task, instruction):
        self.agent.reset(task, instruction)
        self.xyz = []

    def act(self, obs):
        self.xyz.append(self.env.grasp_pose()[0])
        return self.agent.act(obs)


def first_subtask(env, agent, seed):
    """(category, done, closest approach in m to the expert's lowest point) of chain `seed`'s first subtask."""
    chain = sim.sample_chain(seed)
    task, instruction = chain.tasks[0], sim.instruction_for(chain.tasks[0], np.random.default_rng(seed))
    path, _ = diagnose.expert_path(env, chain, seed, task, instruction)         # (T, 3) the expert's path
    act_point = path[path[:, 2].argmin()]                                        # (3,) where it acts
    obs, _ = env.reset(seed=seed, options={"initial_state": chain.initial_state})
    done, _, _ = sim.run_subtask(env, agent, task, instruction, obs)
    closest = np.linalg.norm(np.array(agent.xyz) - act_point, axis=1).min()
    return sim.TASKS[task].category, done, closest


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", choices=["dtp", "baseline"], default="baseline")
    parser.add_argument("--chains", type=int, default=100)
    parser.add_argument("--validation", action="store_true", help="validation chains (seeds 800,000 + i)")
    parser.add_argument("--runs", default="runs", help="folder with the checkpoints")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    try:
        env, agent = evaluate.make_agent(args.policy, scene="A", runs_dir=args.runs, device=torch.device("cpu"), replan=0)
    except sim.FileError as err:
        raise SystemExit(f"error: {err}") from None
    offset = sim.VALIDATION_SEED_OFFSET if args.validation else sim.EVAL_SEED_OFFSET
    rows = collections.defaultdict(list)
    for i in range(args.chains):
        category, done, closest = first_subtask(env, Tracked(agent, env), offset + i)
        rows[category].append((done, closest))
    print(f"{'category':10s} {'n':>4s} {'done':>5s} {'reached, not done':>18s} {'never reached':>14s} {'closest cm (median)':>20s}")
    for category, r in sorted(rows.items()) + [("all", sum(rows.values(), []))]:
        done, closest = np.array([d for d, _ in r]), np.array([c for _, c in r])
        reached = ~done & (closest < REACH_M)
        print(f"{category:10s} {len(r):4d} {done.sum():5d} {reached.sum():18d} {(~done & ~reached).sum():14d} "
              f"{100 * np.median(closest):20.1f}")
    return rows


if __name__ == "__main__":
    main()
