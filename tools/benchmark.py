"""Speed on this CPU of a closed-loop step's parts: the simulator with the expert, the DTM's batch-1 sampling, a policy
step; --only train: an optimiser step of each stage. Median and minimum (on a shared machine: without preemption).

    taskset -c 0 python tools/benchmark.py      # one core; --only expert|dtm|policy for one of them
    python tools/benchmark.py --only train --profile   # ms per training step of both stages, and where it goes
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
import train  # noqa: E402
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


def expert_steps(chains):  # env.step (physics, IK, rendering), the expert and the oracle, as evaluated
    env, frames = sim.TabletopEnv("A"), {"state": []}
    wall, cpu = time.perf_counter(), time.process_time()
    for seed in range(sim.EVAL_SEED_OFFSET, sim.EVAL_SEED_OFFSET + chains):
        sim.run_chain(env, sim.sample_chain(seed), sim.Expert(env), seed=seed, record=frames)
    wall, cpu, n = time.perf_counter() - wall, time.process_time() - cpu, len(frames["state"])
    print(f"expert: {n} control steps, static camera {env.image_size} px and gripper camera {env.gripper_size} px: "
          f"{n / wall:.0f} steps/s wall clock, {n / cpu:.0f} per CPU second")


def dtm_sampling():  # what evaluate.py pays per plan
    model, vocab, config, _ = dtm.load_dtm("runs/dtm.pt")
    rgb, start = torch.rand(1, 3, config.image_size, config.image_size), torch.zeros(1, dtm.POINT_DIM)  # (1, 3, H, W)
    tokens = vocab.encode(" ".join(vocab.words[1:3]))[None]  # (1, L)
    for method, steps, repeats in (("ddim", config.ddim_steps, 50), ("ddpm", None, 5)):
        med, low = timed(lambda: model.sample(rgb, tokens, method=method, steps=steps, start=start), repeats)
        print(f"DTM {f'DDIM-{steps}' if steps else f'DDPM-{config.K}'}, batch 1: median {med:.1f} ms, min {low:.1f} ms")


def policy_step():  # the tiny-default DTP with a full history; random weights time the same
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


def training_steps(profile, repeats=30):
    """ms per optimiser step of both stages at the tiny defaults on runs/dtm.pt's data, as train.py steps them."""
    dtm_model, vocab, _, path = dtm.load_dtm("runs/dtm.pt")
    demos = sim.load_demonstrations(path)
    generator, cpu = torch.Generator().manual_seed(0), torch.device("cpu")
    config = dtm.DTMConfig()  # stage 1
    data = train.prepare_dtm_data(demos, config, cpu)
    model, ema, optimiser, schedule = train.build_dtm(config, vocab, cpu)

    def step_dtm():
        idx = data["train"][torch.randint(len(data["train"]), (config.batch_size,), generator=generator)]
        train.dtm_step(model, ema, optimiser, schedule, train.dtm_batch(data, idx, generator), 1, config)

    pconfig = PolicyConfig(image_size=config.image_size, gripper_size=config.gripper_size, image_dim=config.dim,
                           vocab_size=len(vocab), max_len=vocab.max_len, n_points=config.n_points)  # stage 2
    policy = DTPPolicy(pconfig)
    policy.image_encoder.load_state_dict(dtm_model.image_encoder.state_dict())
    pdata = train.prepare_policy_data(demos, policy, vocab, cpu)
    policy.state_encoder.set_stats(pdata["state"])
    popt = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], fused=True)
    constant, frames = torch.optim.lr_scheduler.LambdaLR(popt, lambda step: 1.0), torch.arange(len(pdata["state"]))

    def step_policy():
        train.policy_step(policy, popt, constant, train.sample_windows(pdata, frames, pconfig, generator), 1)

    for name, fn in (("DTM", step_dtm), ("policy (DTP)", step_policy)):
        med, low = timed(fn, repeats)
        print(f"{name} training step at {torch.get_num_threads()} threads: median {med:.1f} ms, min {low:.1f} ms",
              flush=True)
        if profile:
            with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU], record_shapes=True) as prof:
                for _ in range(10):
                    fn()
            print(prof.key_averages(group_by_input_shape=True).table(
                sort_by="self_cpu_time_total", row_limit=12, max_name_column_width=40, max_shapes_column_width=60))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--only", choices=["expert", "dtm", "policy", "train"], help="run one benchmark")
    parser.add_argument("--profile", action="store_true", help="with --only train: torch.profiler's top operators")
    parser.add_argument("--chains", type=int, default=20, help="evaluation chains the expert plays")
    args = parser.parse_args(argv)
    try:
        if args.only == "train":  # at torch's default threads, as train.py runs
            return training_steps(args.profile)
        torch.set_num_threads(1)  # as evaluate.py runs the networks
        if args.only in (None, "expert"):
            expert_steps(args.chains)
        if args.only in (None, "dtm"):
            dtm_sampling()
        if args.only in (None, "policy"):
            policy_step()
    except sim.FileError as err:
        raise SystemExit(f"error: {err}") from None


if __name__ == "__main__":
    main()
