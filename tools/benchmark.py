"""Speed of the three things a closed-loop step runs, on this CPU: the simulator with the scripted expert,
the DTM's batch-1 sampling, and one control step of the policy. Median and minimum of many runs: on a
shared machine the minimum is the cost without preemption.

    taskset -c 0 python tools/benchmark.py            # all three, one core
    python tools/benchmark.py --only expert           # or one of: expert, dtm, policy
"""
import argparse
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import dtm  # noqa: E402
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


def expert_speed(n_chains, scene="A"):
    """Control steps per second of the expert on evaluation chains: env.step (physics, IK, rendering), the
    expert and the oracle, as in evaluation. Wall clock and CPU time (the latter ignores other processes)."""
    env = sim.TabletopEnv(scene)
    frames = {"state": []}
    wall, cpu = time.perf_counter(), time.process_time()
    for i in range(n_chains):
        seed = sim.EVAL_SEED_OFFSET + i
        sim.run_chain(env, sim.sample_chain(seed), sim.Expert(env), seed=seed, record=frames)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    n = len(frames["state"])
    print(f"expert: {n} control steps at {env.image_size} px in scene {scene}: {n / wall:.0f} steps/s wall clock, "
          f"{n / cpu:.0f} per CPU second")
    env.close()


def dtm_latency(path):
    """Batch-1 sampling of a trained DTM (what evaluate.py pays per plan): DDIM with its steps, and DDPM-K."""
    model, vocab, config, _ = dtm.load_dtm(path)
    rgb = torch.rand(1, 3, config.image_size, config.image_size)  # (1, 3, H, W)
    tokens = vocab.encode(" ".join(vocab.words[1:3]))[None]  # (1, L)
    start = torch.zeros(1, 2)  # (1, 2) p_t, inpainted as in evaluation
    for method, steps, repeats in (("ddim", config.ddim_steps, 50), ("ddpm", None, 5)):
        med, low = timed(lambda: model.sample(rgb, tokens, method=method, steps=steps, start=start), repeats)
        name = f"DDIM-{steps}" if method == "ddim" else f"DDPM-{config.K}"
        print(f"DTM {name}, batch 1: median {med:.1f} ms, min {low:.1f} ms")


def policy_latency(n_steps=200):
    """PolicyRunner.act of the tiny-default DTP with a full history (random weights: the time does not depend on them)."""
    vocab = dtm.Vocabulary.build(["open the drawer"])
    config = PolicyConfig(vocab_size=len(vocab), max_len=vocab.max_len)
    runner = PolicyRunner(DTPPolicy(config), vocab)
    runner.reset("open the drawer")
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (config.image_size, config.image_size, 3), dtype=np.uint8)
    state, traj = rng.normal(size=7).astype(np.float32), rng.uniform(-1, 1, (config.n_points, 2))
    for _ in range(config.history):  # fill the history
        runner.act(rgb, state, traj)
    med, low = timed(lambda: runner.act(rgb, state, traj), n_steps)
    print(f"policy: PolicyRunner.act (DTP, history {config.history}, dim {config.dim}): median {med:.2f} ms, "
          f"min {low:.2f} ms per control step")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--only", choices=["expert", "dtm", "policy"], help="run one benchmark")
    parser.add_argument("--chains", type=int, default=20, help="evaluation chains the expert plays")
    parser.add_argument("--dtm", default="runs/dtm.pt", help="the trained DTM to time")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)  # as evaluate.py runs the networks
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread")
    if args.only in (None, "expert"):
        expert_speed(args.chains)
    if args.only in (None, "dtm"):
        try:
            dtm_latency(args.dtm)
        except sim.FileError as err:
            raise SystemExit(f"error: {err}") from None
    if args.only in (None, "policy"):
        policy_latency()


if __name__ == "__main__":
    main()
