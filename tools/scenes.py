"""The four scenes A, B, C, D side by side, from the static camera, in one initial state (what both cameras see at
the sizes the policy gets: the README's rollout GIF, evaluate.py --gif).

    python tools/scenes.py [docs/scenes.png]
"""
import os
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import sim  # noqa: E402

if __name__ == "__main__":
    path = sys.argv[1] if len(sys.argv) > 1 else "docs/scenes.png"
    fig, axes = plt.subplots(1, len(sim.SCENES), figsize=(3 * len(sim.SCENES), 3.2))
    for ax, scene in zip(axes, sim.SCENES):
        env = sim.TabletopEnv(scene, 200)  # 200 px: larger than the policy's camera, to show the scene
        env.reset(seed=0)
        ax.imshow(env.render())
        ax.set_title(f"scene {scene}")
        ax.axis("off")
        env.close()
    fig.tight_layout()
    print(sim.atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=100)))
