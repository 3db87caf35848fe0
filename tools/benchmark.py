"""Speed of what a closed-loop step runs, on this CPU: the simulator with the scripted expert, the DTM's
batch-1 sampling, one control step of the policy. Median and minimum of many calls: on a shared machine
the minimum is the cost without preemption.

    taskset -c 0 python tools/benchmark.py      # one core; --only expert|dtm|policy for one of them
"""
import argparse
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import dtm  # noqa: E402
import evaluate  # noqa: E402
import sim  # noqa: E402
from policy import DTPPolicy, PolicyConfig, PolicyRunner  # noqa: E402


def timed(fn, repeats):
    """(median, min) wall milliseconds of fn() over `repeats` calls, after one warm-up call."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(1000 * (time.perf_counter() - t0))
    return np.median(times), min(times)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--only", choices=["expert", "dtm", "policy"], help="run one benchmark")
    parser.add_argument("--chains", type=int, default=20, help="evaluation chains the expert plays")
    parser.add_argument("--dtm", default="runs/dtm.pt", help="the trained DTM to time")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)  # as evaluate.py runs the networks
    if args.only in (None, "expert"):  # env.step (physics, IK, rendering), the expert and the oracle, as evaluated
        env, frames = sim.TabletopEnv("A"), {"state": []}
        wall, cpu = time.perf_counter(), time.process_time()
        for seed in range(sim.EVAL_SEED_OFFSET, sim.EVAL_SEED_OFFSET + args.chains):
            sim.run_chain(env, sim.sample_chain(seed), sim.Expert(env), seed=seed, record=frames)
        wall, cpu, n = time.perf_counter() - wall, time.process_time() - cpu, len(frames["state"])
        print(f"expert: {n} control steps, static camera {env.image_size} px and gripper camera {env.gripper_size} px: "
              f"{n / wall:.0f} steps/s wall clock, {n / cpu:.0f} per CPU second")
    if args.only in (None, "dtm"):  # what evaluate.py pays per plan
        try:
            model, vocab, config, _ = dtm.load_dtm(args.dtm)
        except sim.FileError as err:
            raise SystemExit(f"error: {err}") from None
        rgb, start = torch.rand(1, 3, config.image_size, config.image_size), torch.zeros(1, dtm.POINT_DIM)  # (1, 3, H, W), (1, 3)
        tokens = vocab.encode(" ".join(vocab.words[1:3]))[None]  # (1, L)
        for method, steps, repeats in (("ddim", config.ddim_steps, 50), ("ddpm", None, 5)):
            med, low = timed(lambda: model.sample(rgb, tokens, method=method, steps=steps, start=start), repeats)
            print(f"DTM {f'DDIM-{steps}' if steps else f'DDPM-{config.K}'}, batch 1: median {med:.1f} ms, min {low:.1f} ms")
    if args.only in (None, "policy"):  # the tiny-default DTP with a full history; random weights time the same
        vocab = dtm.Vocabulary.build(["open the drawer"])
        config = PolicyConfig(vocab_size=len(vocab), max_len=vocab.max_len)
        rng, camera = np.random.default_rng(0), sim.Camera(config.image_size)
        plan = rng.uniform(-1, 1, (config.n_points, dtm.POINT_DIM))
        agent = evaluate.PolicyAgent(PolicyRunner(DTPPolicy(config), vocab), camera, lambda *_: plan)
        agent.reset("open_drawer", "open the drawer")
        obs = {"rgb_static": rng.integers(0, 256, (config.image_size, config.image_size, 3), dtype=np.uint8),
               "rgb_gripper": rng.integers(0, 256, (config.gripper_size, config.gripper_size, 3), dtype=np.uint8),
               "state": np.array([0.4, 0.0, 0.1, 0, 0, 0, 0.08], np.float32)}
        for _ in range(config.history):
            agent.act(obs)
        med, low = timed(lambda: agent.act(obs), 200)
        print(f"policy: PolicyAgent.act (the plan follower and the DTP, both cameras, history {config.history}): "
              f"median {med:.2f} ms, min {low:.2f} ms")

if __name__ == "__main__":
    main()
