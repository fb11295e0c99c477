"""scripts/random_walk_occupancy.py: the exact visits of uniform random experience."""

from __future__ import annotations

import numpy as np

from opi_runner.envs.exact_model import ExactModel


def test_visits_per_step_by_hand(load_script) -> None:
    """Start in 0; there action 0 moves to 1 and action 1 ends the episode; both actions of 1
    end it. A random episode visits 0 once and 1 with probability 1/2: per step 2/3 and 1/3.
    Within a 1-step limit it only ever sees 0."""
    model = ExactModel(
        observations=np.array([[0], [1], [2]]),
        next_state=np.array([[1, 2], [2, 2], [-1, -1]]),
        reward=np.zeros((3, 2)),
        terminal=np.array([False, False, True]),
        start_states=np.array([0]),
    )
    visits = load_script("random_walk_occupancy").visits_per_step
    np.testing.assert_allclose(visits(model, horizon=100), [2 / 3, 1 / 3, 0.0])
    np.testing.assert_allclose(visits(model, horizon=1), [1.0, 0.0, 0.0])


def test_visits_per_step_match_random_experience_on_slippery_4x4(load_script) -> None:
    import gymnasium as gym

    from opi_runner.envs.exact_model import from_toy_text
    from opi_runner.experience import collect_random

    env = gym.make("FrozenLake-v1", map_name="4x4", is_slippery=True)
    model = from_toy_text(env)
    exact = load_script("random_walk_occupancy").visits_per_step(model, int(env.spec.max_episode_steps))
    steps = 50_000
    store = collect_random(env, steps, seed=0)
    seen = np.bincount(model.state_indices(store.observations), minlength=model.num_states) / steps
    # Binomial noise of each frequency (episodes make it a little larger): within 5 sigma.
    sigma = np.sqrt(exact * (1 - exact) / steps) + 1e-12
    assert np.all(np.abs(seen - exact) < 5 * sigma), np.c_[seen, exact]
