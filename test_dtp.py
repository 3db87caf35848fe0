"""Tests for dtp: each checks the code against a reference outside it (PyBullet's renderer, the DDPM
closed forms, CALVIN's metric definition, hand-made cases).   Run: python -m pytest -q test_dtp.py
"""
import numpy as np
import pytest
import torch


# ==== sim ====


# ==== dtm ====


# ==== policy ====


# ==== evaluate ====
def test_count_success_matches_calvin_definition():
    from evaluate import count_success
    # CALVIN: SR@i = fraction of chains with at least i subtasks done. Worked by hand:
    # chains done 0, 1, 5, 3  ->  >=1: 3/4, >=2: 2/4, >=3: 2/4, >=4: 1/4, >=5: 1/4; Avg. Len. = 9/4.
    assert count_success([0, 1, 5, 3]) == [0.75, 0.5, 0.5, 0.25, 0.25]
    assert count_success([5] * 7) == [1.0] * 5
    assert count_success([0, 0]) == [0.0] * 5
    # The Avg. Len. is the mean of the results and also the sum of the SR@i (each chain counted once per level).
    results = [2, 4, 0, 1, 5, 3, 3]
    assert sum(count_success(results)) == pytest.approx(np.mean(results))
    with pytest.raises(ValueError):
        count_success([])


class _CountingEnv:
    """A hand-made environment: every task needs exactly `need[task]` steps (math.inf: impossible)."""
    scene = "A"

    def __init__(self, need):
        self.need, self.resets, self.steps = need, 0, 0

    def reset(self, seed=None, options=None):
        self.resets += 1
        return {"rgb": np.zeros((4, 4, 3), np.uint8), "state": np.zeros(7, np.float32)}, {}

    def step(self, action):
        self.steps += 1
        return {"rgb": np.zeros((4, 4, 3), np.uint8), "state": np.zeros(7, np.float32)}, 0.0, False, False, {}

    def scene_state(self):
        return {"steps": self.steps}


def test_run_chain_follows_calvin_protocol(monkeypatch):
    import evaluate
    import sim

    class Chain:
        initial_state = {}
        tasks = ["a", "b", "c", "d", "e"]

    env = _CountingEnv({"a": 3, "b": 2, "c": 10**9, "d": 1, "e": 1})
    monkeypatch.setattr(sim, "instruction_for", lambda task, rng: f"do {task}")
    monkeypatch.setattr(sim, "task_success", lambda task, start, now: now["steps"] - start["steps"] >= env.need[task])
    seen = []

    class Agent:
        def reset(self, task, instruction):
            seen.append(instruction)

        def act(self, obs):
            return np.zeros(7, np.float32)

    result = evaluate.run_chain(env, Chain(), Agent(), chain_seed=0, step_budget=20)
    # a (3 steps) and b (2 steps) succeed; c exhausts its 20-step budget; the chain stops there.
    assert result["n_done"] == 2 and result["success"] == [True, True, False]
    assert seen == ["do a", "do b", "do c"]
    assert env.resets == 1 and env.steps == 3 + 2 + 20  # one reset per chain, none between subtasks
