"""How often uniform random experience visits each state-action pair of slippery FrozenLake.

Exact, from the env's model: the expected visits of every live state in one episode of the
uniform random policy within the time limit (the start distribution pushed through the
transition matrix step by step), divided by the expected episode length, give each pair's
visits per random step. A pair the split test must tell apart from its neighbours needs
dozens of samples, so the rarest pairs set the random-experience budget of
``scripts/stochastic_budget.py``.

Usage::

    .venv/bin/python scripts/random_walk_occupancy.py --maps 4x4 8x8
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np

from opi_runner.envs.exact_model import ExactModel, from_toy_text


def visits_per_step(model: ExactModel, horizon: int) -> np.ndarray:
    """``(S,)`` expected visits per random step of every state (0 for terminal states): each of
    its ``A`` actions is tried ``1 / A`` of that."""
    num_states, num_actions = model.num_states, model.num_actions
    live = ~model.terminal
    step = np.zeros((num_states, num_states))  # live -> live under the uniform random policy
    nxt, p = model.outcome_states, model.outcome_probabilities
    for s in np.flatnonzero(live):
        for t, q in zip(nxt[s].reshape(-1), p[s].reshape(-1)):
            if t >= 0 and live[t]:
                step[s, t] += q / num_actions
    here = np.zeros(num_states)
    here[model.start_states] = 1.0 / len(model.start_states)
    visits = np.zeros(num_states)
    for _ in range(horizon):  # one step per time step: visits within the limit, exactly
        visits += here
        here = here @ step
    return visits / visits.sum()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--maps", nargs="+", choices=["4x4", "8x8"], default=["4x4", "8x8"])
    parser.add_argument("--samples", type=int, default=30, help="visits per pair the budget line asks for")
    args = parser.parse_args(argv)
    for map_name in args.maps:
        env = gym.make("FrozenLake-v1", map_name=map_name, is_slippery=True)
        model = from_toy_text(env)
        rate = visits_per_step(model, int(env.spec.max_episode_steps))[~model.terminal] / model.num_actions
        rarest = np.sort(rate)
        print(
            f"FrozenLake {map_name} slippery: {len(rate) * model.num_actions} live pairs; visits per 10^6 random "
            f"steps of the 6 rarest: {', '.join(f'{r * 1e6:.2f}' for r in rarest[:6])}; "
            f"{args.samples} expected visits of every pair take {args.samples / rarest[0]:,.0f} random steps"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
