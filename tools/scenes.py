"""The four scenes A, B, C, D side by side, from the static camera, in one initial state; and what both cameras see
while the expert lifts a block, at the sizes the policy gets (64 px static, 32 px gripper camera).

    python tools/scenes.py [docs/scenes.png docs/gripper_camera.png]
"""
import itertools
import os
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import sim  # noqa: E402


def save_scenes_png(path, image_size=200, seed=0):
    fig, axes = plt.subplots(1, len(sim.SCENES), figsize=(3 * len(sim.SCENES), 3.2))
    for ax, scene in zip(axes, sim.SCENES):
        env = sim.TabletopEnv(scene, image_size)
        env.reset(seed=seed)
        ax.imshow(env.render())
        ax.set_title(f"scene {scene}")
        ax.axis("off")
        env.close()
    fig.tight_layout()
    sim.atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=100))
    plt.close(fig)
    return path


def save_grasp_png(path, seed=0, moments=6):
    """The static and the gripper camera at `moments` steps of the expert's lift (the first chain from `seed` on that
    starts with one), evenly from the start to the grasp (its first close command), then 5 steps into the lift."""
    seed = next(s for s in itertools.count(seed) if sim.sample_chain(s).tasks[0].startswith("lift"))
    env, chain = sim.TabletopEnv("A"), sim.sample_chain(seed)
    task = chain.tasks[0]
    obs, _ = env.reset(seed=seed, options={"initial_state": chain.initial_state})
    frames, expert = [obs], sim.Expert(env)
    expert.reset(task)
    while (action := expert.act(obs))[6] > 0 or len(frames) < 2:
        obs = env.step(action)[0]
        frames.append(obs)
    grasp = len(frames) - 1  # the frame the expert closes on
    for _ in range(5):
        obs = env.step(action)[0]
        frames.append(obs)
        action = expert.act(obs)
    env.close()
    picks = [round(i * grasp / (moments - 2)) for i in range(moments - 1)] + [len(frames) - 1]
    fig, axes = plt.subplots(2, moments, figsize=(2 * moments, 4.3))
    for col, t in enumerate(picks):
        for row, key in enumerate(("rgb_static", "rgb_gripper")):
            axes[row, col].imshow(frames[t][key])
            axes[row, col].axis("off")
        axes[0, col].set_title(f"step {t}" + (" (grasp)" if t == grasp else ""), fontsize=9)
    fig.suptitle(f"{task}: rgb_static (top) and rgb_gripper (bottom)", fontsize=10)
    fig.tight_layout()
    sim.atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=100))
    plt.close(fig)
    return path


if __name__ == "__main__":
    print(save_scenes_png(sys.argv[1] if len(sys.argv) > 1 else "docs/scenes.png"))
    print(save_grasp_png(sys.argv[2] if len(sys.argv) > 2 else "docs/gripper_camera.png"))
