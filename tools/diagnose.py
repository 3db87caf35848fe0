"""Where does the closed loop fail: the DTM's plans or the policy; on the way, or where the task is done?

Plays chains' first subtasks (SR@1) with evaluate.py's agent, planned by the DTM or (--trajectory oracle: what perfect
plans reach) by the expert's path from where the arm is; per category: done, reached (REACH_M) not done, never reached.

    python tools/diagnose.py --trajectory oracle --whole --chains 100   # whole chains, the expert's path in each
    python tools/diagnose.py --plan-error --chains 100   # the DTM's plans at first and later subtask starts
    python tools/diagnose.py --policy baseline --validation --chains 100   # where the GR-1 baseline fails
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

REACH_M = 0.02  # within 2 cm of where the expert acts: about one pixel of the static camera


def expert_plan(env, chain, seed, task, instruction, n_points, actions=()):
    """The expert's grasp-point path (T, 3) world xyz, recorded as demonstrations are, from where `actions` lead (a
    reset and the same actions replay a state bit for bit) -> (its label at its start (N, 3), done, steps, path)."""
    obs = env.reset(seed=seed, options={"initial_state": chain.initial_state})[0]
    for action in actions:
        obs = env.step(action)[0]
    record = {"ee_xyz": []}
    done, steps, _ = sim.run_subtask(env, sim.Expert(env), task, instruction, obs, record=record,
                                     follow_through=sim.FOLLOW_THROUGH)
    path, camera = np.array(record["ee_xyz"]), env.camera  # (T, 3)
    plan = dtm.make_labels(path, [0], [len(path)], camera.intrinsics, camera.extrinsics, env.image_size, n_points)[0]
    return plan, done, steps, path


class ExpertPathAgent:
    """evaluate.PolicyAgent given, as each plan, the expert's path from where the chain is: a second env replays the
    chain's actions so far, so a stuck replan gets the expert's path from where the gripper is stuck."""

    def __init__(self, runner, env):
        self.replay = sim.TabletopEnv(env.scene, env.image_size, env.gripper_size)
        self.n_points = runner.config.n_points
        self.agent = evaluate.PolicyAgent(runner, env.camera, self.expert_path)

    def start_chain(self, seed):
        self.chain, self.seed, self.actions = sim.sample_chain(seed), seed, []

    def play(self, env, n_chains, offset):  # evaluate.evaluate_chains, each chain's seed told before it starts
        chains, t0 = [], time.time()
        for seed in range(offset, offset + n_chains):
            self.start_chain(seed)
            chains.append(evaluate.play_chain(env, self, seed))
            print(f"chain {len(chains)}/{n_chains}: {chains[-1]['n_done']}/5 done", flush=True)
        return evaluate.summarise(chains, seconds=time.time() - t0, scene=env.scene, step_budget=sim.STEP_BUDGET)

    def expert_path(self, rgb, instruction, start, seed):  # the planner: the chain's actions so far take the replay
        return expert_plan(self.replay, self.chain, self.seed, self.task, instruction, self.n_points, self.actions)[0]

    def reset(self, task, instruction):
        self.task = task
        self.agent.reset(task, instruction)

    def act(self, obs):
        self.actions.append(self.agent.act(obs))
        return self.actions[-1]


class PlanErrorAgent(ExpertPathAgent):
    """evaluate.py's DTP agent, its DTM's plans; at each subtask's first frame the plan's pixel error against the
    expert's path from the state the chain reached (the replay) -> rows {"k": subtask index, "task", "ade", "fde",
    "expert_done": whether that path does the subtask; where it does not, it is no reference}."""

    def __init__(self, runner, env, planner):
        super().__init__(runner, env)
        self.dtm_planner, self.agent.planner, self.rows = planner, self.plan, []

    def plan(self, rgb, instruction, start, seed):
        plan = self.dtm_planner(rgb, instruction, start, seed)
        if self.agent.t == 0:  # the subtask's first plan; stuck replans are not a subtask start
            true, done, _, _ = expert_plan(self.replay, self.chain, self.seed, self.task, instruction, self.n_points,
                                           self.actions)
            uv, uv_true = (dtm.denormalise_pixels(torch.as_tensor(np.asarray(x, np.float64)), len(rgb))
                           for x in (plan, true))
            d = (uv - uv_true).norm(dim=-1).numpy()  # (N,) px
            self.rows.append({"k": self.chain.tasks.index(self.task), "task": self.task,
                              "ade": float(d.mean()), "fde": float(d[-1]), "expert_done": bool(done)})
        return plan


def print_plan_errors(rows):
    """First against later subtask starts: n, ADE and FDE (mean / median px), and later / first ADE; only the starts
    from which the expert's path does the subtask (a path that fails there is no reference)."""
    dropped = [r for r in rows if not r["expert_done"]]
    rows = [r for r in rows if r["expert_done"]]
    print("\nthe DTM's plans against the expert's path from the state reached:  n  ADE px mean / median  FDE px")
    ade = {}
    for name, keep in (("first subtasks", lambda k: k == 0), ("later subtasks", lambda k: k > 0)):
        a, f = (np.array([r[key] for r in rows if keep(r["k"])]) for key in ("ade", "fde"))
        ade[name] = a.mean() if len(a) else float("nan")
        print(f"  {name:24s} {len(a):4d} {ade[name]:8.2f} / {np.median(a) if len(a) else float('nan'):.2f}  "
              f"{f.mean() if len(f) else float('nan'):6.2f} / {np.median(f) if len(f) else float('nan'):.2f}")
    print(f"  later / first ADE: {ade['later subtasks'] / ade['first subtasks']:.2f}x")
    where = ", ".join(f"{r['task']} at {r['k']}" for r in dropped) or "none"
    print(f"  left out: {len(dropped)} starts the expert's path fails from ({where})")
    return ade


def first_subtasks(env, own_agent, trajectory, n_chains, offset):
    """The chains' first subtasks, a line each, then a row per category -> [(task, done)]."""
    runner, attempts, phases = own_agent.runner, [], {}
    agent = ExpertPathAgent(runner, env) if trajectory == "oracle" else own_agent  # the agent evaluate.py runs
    for seed in range(offset, offset + n_chains):
        chain = sim.sample_chain(seed)
        task = chain.tasks[0]
        instruction = sim.instruction_for(task, np.random.default_rng(seed))  # as sim.run_chain draws it
        _, _, expert_steps, path = expert_plan(env, chain, seed, task, instruction, runner.config.n_points)
        if trajectory == "oracle":
            agent.start_chain(seed)
        obs, _ = env.reset(seed=seed, options={"initial_state": chain.initial_state})
        record = {"ee_xyz": []}  # the grasp point before each action
        ok, steps, _ = sim.run_subtask(env, agent, task, instruction, obs, record=record)
        attempts.append((task, ok))
        closest = np.linalg.norm(np.array(record["ee_xyz"]) - path[path[:, 2].argmin()], axis=1).min()
        phases.setdefault(sim.TASKS[task].category, []).append((ok, closest))
        print(f"{seed - offset:4d} {task:24s} {'done' if ok else 'fail'} in {steps:3d} steps (expert {expert_steps:3d}); "
              f"closest to where the expert acts {100 * closest:.1f} cm", flush=True)
    print("\nfirst subtasks per category:    n  done  reached, not done  never reached  closest cm (median)")
    for category, rows in sorted(phases.items()) + [("all", sum(phases.values(), []))]:
        done, closest = np.array([d for d, _ in rows]), np.array([c for _, c in rows])
        reached = ~done & (closest < REACH_M)
        print(f"  {category:26s} {len(rows):4d} {done.sum():5d} {reached.sum():18d} {(~done & ~reached).sum():14d} "
              f"{100 * np.median(closest):20.1f}")
    return attempts


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", choices=["dtp", "baseline"], default="dtp")
    parser.add_argument("--trajectory", choices=["dtm", "oracle"], default="dtm", help="the DTP's plans")
    parser.add_argument("--chains", type=int, default=20)
    parser.add_argument("--validation", action="store_true", help="validation chains (seeds 800,000 + i)")
    parser.add_argument("--scene", choices=sim.SCENES, default="A")
    parser.add_argument("--json", help="write the success rates (overall, per category, per task) here")
    parser.add_argument("--whole", action="store_true", help="with --trajectory oracle: whole chains, every subtask "
                        "given the expert's path from where the chain is (compare evaluate.py --chains N)")
    parser.add_argument("--plan-error", action="store_true", help="evaluate.py's chains with the DTM's plans; each "
                        "subtask's first plan against the expert's path from the state reached")
    parser.add_argument("--device", default="auto", help="auto (cuda, mps, cpu), or force one")
    args = parser.parse_args(argv)
    if args.whole and args.trajectory != "oracle":
        parser.error("--whole plays evaluate.py's chains with --trajectory oracle (the DTM's: evaluate.py --chains N)")
    if args.policy == "baseline" and (args.trajectory != "dtm" or args.whole):
        parser.error("the baseline reads no plan: --trajectory and --whole are for the DTP")
    if args.plan_error and (args.policy != "dtp" or args.trajectory != "dtm" or args.whole):
        parser.error("--plan-error measures the DTP's own DTM plans: drop --policy, --trajectory and --whole")
    if args.chains < 1:
        parser.error(f"--chains must be >= 1, got {args.chains}")
    torch.set_num_threads(1)
    try:
        env, own_agent = evaluate.make_agent(args.policy, scene=args.scene, runs_dir=evaluate.RUNS,
                                             device=dtm.pick_device(args.device))
    except sim.FileError as err:
        raise SystemExit(f"error: {err}") from None
    offset = sim.VALIDATION_SEED_OFFSET if args.validation else sim.EVAL_SEED_OFFSET
    if args.whole:  # evaluate.py's chains and tables, the expert's path as every plan
        results = ExpertPathAgent(own_agent.runner, env).play(env, args.chains, offset)
        evaluate.print_results(results, "expert path")
        if args.json:
            evaluate.write_json({**results, "trajectory": "oracle", "seed_offset": offset}, args.json)
        return results
    if args.plan_error:  # evaluate.py's chains, its plans measured where each subtask starts
        agent = PlanErrorAgent(own_agent.runner, env, own_agent.planner)
        results = agent.play(env, args.chains, offset)
        evaluate.print_results(results, "dtp")
        print_plan_errors(agent.rows)
        if args.json:
            evaluate.write_json({**results, "seed_offset": offset, "plan_errors": agent.rows}, args.json)
        return results
    attempts = first_subtasks(env, own_agent, args.trajectory, args.chains, offset)
    (per_task, per_cat), rate = evaluate.success_table(attempts), float(np.mean([ok for _, ok in attempts]))
    print(f"{args.policy}{', trajectory=' + args.trajectory if args.policy == 'dtp' else ''}: first subtask done in "
          f"{rate:.2f} of {len(attempts)} chains (SR@1), {'validation' if args.validation else 'evaluation'} seeds")
    if args.json:  # evaluate.py's keys: SR@1 only, and every subtask here is a first one
        evaluate.write_json({"trajectory": args.trajectory, "seed_offset": offset,
                             "success_rates": [rate], "n_chains": len(attempts), "per_category": per_cat,
                             "first_per_category": per_cat, "per_task": per_task}, args.json)


if __name__ == "__main__":
    main()
