"""CALVIN-style long-horizon evaluation of the DTP, its GR-1 baseline and the scripted expert
(paper Section IV-A; CALVIN's protocol, Mees et al. 2022). It owns the metric, the agent that turns the
DTM's plan into the policy's p_{t:T} at test time, and the results table, JSON and pictures.

    python evaluate.py --chains 20                      # the DTP: runs/dtm.pt + runs/policy.pt
    python evaluate.py --chains 20 --policy baseline    # GR-1 without trajectories: runs/policy_baseline.pt
    python evaluate.py --chains 20 --policy expert      # the scripted expert, the upper bound

The protocol, as CALVIN's `evaluate_policy` (sim.run_chain): each chain of 5 subtasks starts with one
reset into its sampled initial state; there is no reset between subtasks (the robot carries on from
where the last subtask left it); each subtask gets a budget of control steps, the task oracle is
checked after every step, and the chain stops at the first failure.  SR@i is the fraction of chains
with at least i subtasks done, Avg. Len. the mean number done (`count_success`).

Writes runs/eval_<policy>.json (the numbers), runs/eval_success.png (SR@1..5 of every policy
evaluated so far), runs/eval_<policy>_trajectories.png (the DTM's trajectories drawn on the frames
where they were generated) and, with --gif, a rollout of the first chain.
"""
import argparse
import json
import os
import sys
import time

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from PIL import Image  # noqa: E402

import dtm  # noqa: E402
import sim  # noqa: E402
from policy import PolicyRunner, load_policy  # noqa: E402

RUNS = "runs"


# 1. the metric --------------------------------------------------------------------------------
def count_success(results):
    """CALVIN's metric. results: number of subtasks done in a row per chain (0..5).
    Returns [SR@1, ..., SR@5]: SR@i = fraction of chains with at least i subtasks done."""
    results = np.asarray(results)
    if results.size == 0:
        raise ValueError("count_success needs at least one chain result")
    return [float(np.mean(results >= i)) for i in range(1, 6)]


# 2. the agents -----------------------------------------------------------------------------------
PLAN_WINDOW = 4.0  # plan points the gripper may advance along a plan in one step


class PolicyAgent:
    """The learned policy in the protocol's agent interface (`reset(task, instruction)`, `act(obs)`); it sees
    only the instruction, never the task name. With a planner (the DTP), the plan p_{0:T} is made from the
    subtask's first observation (Sec. III-C: "initial visual observations") and, when replan > 0, again every
    `replan` steps; at every step the policy gets p_{t:T}, the rest of the plan from where the gripper is now
    (`remaining_plan`). planner(rgb, instruction, start, seed) -> plan (N, 2): the DTM's sample
    (`dtm_planner`) in evaluation, the expert's own path in tools/diagnose.py's oracle, both followed alike.
    start is the current gripper pixel p_t (the robot state projected as the labels are); the seed counts
    subtasks, so runs are repeatable. Without a planner (the baseline) it only runs the policy."""

    def __init__(self, runner, camera, planner=None, *, replan=0):
        self.runner, self.camera, self.planner, self.replan = runner, camera, planner, replan
        self.generated = []  # (rgb, instruction, plan) of the first subtasks, for the overlay picture
        self.n_subtasks = 0

    def reset(self, task, instruction):
        self.runner.reset(instruction)
        self.instruction, self.t, self.ntraj = instruction, 0, None
        self.plan, self.progress = None, 0.0
        self.n_subtasks += 1

    def gripper_pixel(self, obs):
        """p_t: the grasp point obs["state"][:3] seen by the static camera, normalised as the labels (2,)."""
        uv = dtm.project_points(obs["state"][:3].astype(np.float64), self.camera.intrinsics, self.camera.extrinsics)
        return dtm.normalise_pixels(uv, obs["rgb"].shape[0])

    def act(self, obs):
        if self.planner is not None:
            current = self.gripper_pixel(obs)
            if self.t == 0 or (self.replan > 0 and self.t % self.replan == 0):
                self.plan = self.planner(obs["rgb"], self.instruction, current, self.n_subtasks)  # (N, 2)
                self.progress = 0.0
                if self.t == 0 and len(self.generated) < 16:
                    self.generated.append((obs["rgb"], self.instruction, self.plan))
            self.ntraj, self.progress = remaining_plan(self.plan, self.progress, current)
        self.t += 1
        return self.runner.act(obs["rgb"], obs["state"], traj=self.ntraj)


def remaining_plan(plan, progress, current, window=PLAN_WINDOW):
    """p_{t:T} from a plan made at an earlier step: the rest of the plan from where the gripper is now.

    plan (N, 2): normalised pixels, evenly spaced in time as make_labels' are; progress: the fractional
    plan index reached so far; current (2,): the gripper's pixel now. The gripper's place on the plan is
    the point nearest `current` among indices [progress, progress + window]: it only moves forward, so
    a path that comes back over itself (pressing the button: down, then up along the same pixels) is
    not cut short. From there to the end, the plan is resampled to N points and the first one is
    `current`, as the label of a recorded path starts at the current pixel.
    Returns (ntraj (N, 2) float32, the new progress)."""
    plan = np.asarray(plan, dtype=np.float64)
    n = len(plan)
    hi = min(progress + window, n - 1.0)
    candidates = np.linspace(progress, hi, int(round((hi - progress) * 8)) + 1)  # 1/8-point steps
    progress = float(candidates[np.argmin(np.linalg.norm(dtm.interpolate_path(plan, candidates) - current, axis=1))])
    rest = dtm.interpolate_path(plan, np.linspace(progress, n - 1.0, n))  # (N, 2)
    rest[0] = current
    return rest.astype(np.float32), progress


def dtm_planner(model, vocab, steps):
    """The DTM as PolicyAgent's planner: one DDIM sample p_{t:T} for one frame, (H, W, 3) uint8 -> (N, 2)
    normalised pixels, with the known first point `start` (2,) inpainted and the initial noise from `seed`."""
    device = next(model.parameters()).device

    def plan(rgb, instruction, start, seed):
        x = torch.from_numpy(rgb).to(device).permute(2, 0, 1)[None].float() / 255.0  # (1, 3, H, W)
        tokens = vocab.encode(instruction)[None].to(device)  # (1, L)
        p_t = torch.as_tensor(np.asarray(start, dtype=np.float32), device=device).reshape(1, 2)  # (1, 2)
        generator = torch.Generator(device=device).manual_seed(seed)
        return model.sample(x, tokens, method="ddim", steps=steps, generator=generator, start=p_t)[0].cpu().numpy()

    return plan


# 3. the protocol (the loop itself is sim.run_chain, which the demonstrations use too) -------------
def evaluate_chains(env, agent, *, n_chains, step_budget=None, seed_offset=sim.EVAL_SEED_OFFSET,
                    gif_path=None, progress=True):
    """Evaluate `agent` in `env` on chains seed_offset + 0 .. n_chains-1 (disjoint from the demonstration
    seeds). Returns the results dict written to runs/eval_<policy>.json."""
    if n_chains < 1:
        raise ValueError(f"--chains must be >= 1, got {n_chains}")
    step_budget = step_budget or sim.STEP_BUDGET
    chains, t0 = [], time.time()
    frames = {"rgb": []}
    for i in range(n_chains):
        seed = seed_offset + i
        chain = sim.sample_chain(seed)
        subtasks = sim.run_chain(env, chain, agent, seed=seed, step_budget=step_budget,
                                 record=frames if gif_path and i == 0 else None)
        result = {"n_done": sum(s["success"] for s in subtasks), "tasks": list(chain.tasks),
                  "success": [s["success"] for s in subtasks]}
        chains.append(result)
        if progress:
            avg = np.mean([c["n_done"] for c in chains])
            eta = (time.time() - t0) / (i + 1) * (n_chains - i - 1)
            print(f"chain {i + 1}/{n_chains}: {result['n_done']}/5 done  "
                  f"(running Avg. Len. {avg:.2f}, ETA {eta:.0f} s)", flush=True)
    if gif_path:
        save_gif(frames["rgb"], gif_path)
    return summarise(chains, seconds=time.time() - t0, scene=env.scene, step_budget=step_budget)


def success_table(attempts):
    """attempts: (task, success) pairs -> per task and per category (sim.CATEGORIES) {"attempts", "successes",
    "rate"}, sorted by name."""
    tables = ({}, {})
    for task, ok in attempts:
        for table, key in zip(tables, (task, sim.TASKS[task].category)):
            entry = table.setdefault(key, {"attempts": 0, "successes": 0})
            entry["attempts"] += 1
            entry["successes"] += int(ok)
    for table in tables:
        for entry in table.values():
            entry["rate"] = entry["successes"] / entry["attempts"]
    return [dict(sorted(table.items())) for table in tables]


def summarise(chains, **extra):
    n_done = [c["n_done"] for c in chains]
    per_task, per_category = success_table((task, ok) for c in chains for task, ok in zip(c["tasks"], c["success"]))
    return {"success_rates": count_success(n_done), "avg_len": float(np.mean(n_done)), "per_task": per_task,
            "per_category": per_category, "n_chains": len(chains), **extra, "chains": chains}


# 4. reporting ------------------------------------------------------------------------------------
def format_table(rows):
    """rows: {name: results}. The paper's table: tasks completed in a row 1..5 and Avg. Len."""
    lines = [f"{'':<12} | {'1':>5} {'2':>5} {'3':>5} {'4':>5} {'5':>5} | Avg. Len.",
             "-" * 12 + "-+-" + "-" * 29 + "-+-" + "-" * 9]
    for name, r in rows.items():
        rates = " ".join(f"{sr:5.3f}" for sr in r["success_rates"])
        lines.append(f"{name:<12} | {rates} | {r['avg_len']:.2f}")
    return "\n".join(lines)


def print_results(results, name="policy"):
    print(f"\n{results['n_chains']} chains, scene {results['scene']}, {results['seconds']:.0f} s")
    print(format_table({name: results}))
    print_success(results["per_category"], "per category (attempted subtasks only)")
    print_success(results["per_task"], "per task")


def print_success(table, title):
    print(f"\n{title}:")
    for name, e in table.items():
        print(f"  {name:<28} {e['successes']:>4}/{e['attempts']:<4} {e['rate']:6.1%}")


def write_json(results, path):
    """Atomically write the numbers."""
    text = json.dumps(results, indent=1)
    sim.atomic_write(path, lambda tmp: open(tmp, "w").write(text))


def save_figure(fig, path):
    sim.atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110))
    plt.close(fig)


def plot_success(runs_dir=RUNS, path=None):
    """SR@1..5 of every runs/eval_*.json present, in one plot (the DTP, the baseline, the expert)."""
    path = path or os.path.join(runs_dir, "eval_success.png")
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for name in ("expert", "dtp", "baseline"):
        file = os.path.join(runs_dir, f"eval_{name}.json")
        if os.path.exists(file):
            with open(file) as f:
                r = json.load(f)
            ax.plot(range(1, 6), r["success_rates"], marker="o",
                    label=f"{name} (Avg. Len. {r['avg_len']:.2f}, {r['n_chains']} chains)")
    ax.set(xlabel="tasks completed in a row", ylabel="success rate", ylim=(0, 1.02), xticks=range(1, 6))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)
    return path


def plot_generated(generated, path):
    """The DTM's trajectories drawn on the frames where they were generated (start: green, end: red)."""
    n = len(generated)
    cols = min(n, 4)
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(2.6 * cols, 2.9 * rows), squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    for ax, (rgb, instruction, ntraj) in zip(axes.flat, generated):
        uv = dtm.denormalise_pixels(ntraj, rgb.shape[0])  # (N, 2) pixels
        ax.imshow(rgb, extent=(0, rgb.shape[1], rgb.shape[0], 0))  # pixel (u, v) sits at u+0.5, v+0.5
        ax.plot(uv[:, 0], uv[:, 1], "-", color="yellow", lw=1.5)
        ax.scatter(uv[:, 0], uv[:, 1], c=np.linspace(0, 1, len(uv)), cmap="RdYlGn_r", s=9, zorder=3)
        ax.set_title(instruction, fontsize=7)
    fig.tight_layout()
    save_figure(fig, path)


def save_gif(frames, path, scale=4):
    """A rollout GIF at 20 fps, frames upscaled `scale` times (nearest neighbour) for viewing."""
    if not frames:
        return
    images = [Image.fromarray(f).resize((f.shape[1] * scale, f.shape[0] * scale), Image.NEAREST) for f in frames]
    sim.atomic_write(path, lambda tmp: images[0].save(tmp, save_all=True, append_images=images[1:], duration=50, loop=0))


# 5. command line ---------------------------------------------------------------------------------
def make_agent(policy, *, scene, runs_dir, device, replan):
    """Build the environment and the agent to evaluate. Returns (env, agent)."""
    if policy == "expert":
        env = sim.TabletopEnv(scene=scene)
        return env, sim.Expert(env)
    ckpt = os.path.join(runs_dir, "policy.pt" if policy == "dtp" else "policy_baseline.pt")
    model, vocab, config = load_policy(ckpt, device)
    if config.use_traj != (policy == "dtp"):
        raise SystemExit(f"error: {ckpt} is a {'DTP' if config.use_traj else 'baseline'} checkpoint; "
                         f"use --policy {'dtp' if config.use_traj else 'baseline'}")
    env = sim.TabletopEnv(scene=scene, image_size=config.image_size)
    runner = PolicyRunner(model, vocab, device=device)
    if not config.use_traj:
        return env, PolicyAgent(runner, env.camera, replan=replan)
    dtm_model, dtm_vocab, dtm_config, _ = dtm.load_dtm(os.path.join(runs_dir, "dtm.pt"), device)
    if dtm_config.image_size != config.image_size:
        raise SystemExit(f"error: {runs_dir}/dtm.pt was trained at {dtm_config.image_size} px but the policy at "
                         f"{config.image_size} px; retrain one of them with the same image size")
    return env, PolicyAgent(runner, env.camera, dtm_planner(dtm_model, dtm_vocab, dtm_config.ddim_steps), replan=replan)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--chains", type=int, default=20, help="number of evaluation chains (default 20)")
    parser.add_argument("--policy", choices=["dtp", "baseline", "expert"], default="dtp")
    parser.add_argument("--scene", choices=sim.SCENES, default="A", help="evaluation scene (default A)")
    parser.add_argument("--replan", type=int, default=0,
                        help="DTP: also ask the DTM for a new plan every K steps (default 0: one plan per subtask, "
                             "from its first frame; the policy always gets the rest of the latest plan)")
    parser.add_argument("--runs", default=RUNS, help="folder with the checkpoints; results are written there too")
    parser.add_argument("--json", default=None, help="where to write the numbers (default runs/eval_<policy>.json)")
    parser.add_argument("--gif", default=None, help="save a rollout GIF of the first chain here")
    parser.add_argument("--device", default="auto", help="auto (cuda, mps, cpu), or force one")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1: fastest at batch 1)")
    args = parser.parse_args(argv)
    if args.chains < 1:
        parser.error("--chains must be >= 1")
    if args.replan < 0:
        parser.error("--replan must be >= 0")
    # Batch-1 inference of a small network: one thread is faster than two (the hand-off costs more than the
    # matrix products), and much faster when the other core is busy.
    torch.set_num_threads(args.threads)
    try:
        env, agent = make_agent(args.policy, scene=args.scene, runs_dir=args.runs, device=dtm.pick_device(args.device),
                                replan=args.replan)
    except sim.FileError as err:  # a missing, stale or corrupt checkpoint: one line that says what to do
        raise SystemExit(f"error: {err}") from None
    results = evaluate_chains(env, agent, n_chains=args.chains, gif_path=args.gif)
    results.update(policy=args.policy, replan=args.replan)
    print_results(results, name=args.policy)
    json_path = args.json or os.path.join(args.runs, f"eval_{args.policy}.json")
    write_json(results, json_path)
    written = [json_path, plot_success(args.runs)]
    if isinstance(agent, PolicyAgent) and agent.generated:
        written.append(os.path.join(args.runs, f"eval_{args.policy}_trajectories.png"))
        plot_generated(agent.generated, written[-1])
    if args.gif:
        written.append(args.gif)
    print("wrote " + ", ".join(written))
    return results


if __name__ == "__main__":
    main(sys.argv[1:])
