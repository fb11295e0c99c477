"""The paper's environments, registered with Gymnasium under the ``opi/`` namespace.

Registration happens on ``import opi_runner`` (entry points by string, so a fresh worker
process that imports the package can ``gymnasium.make`` any of them).
"""

from __future__ import annotations

from gymnasium.envs.registration import register, registry

MAX_EPISODE_STEPS = 20
PUCKS_ENTRY_POINT = "opi_runner.envs.pucks_world:PucksWorldEnv"

# id -> (entry point, default kwargs). The continuous pucks tasks follow SPEC 1.1 / Table 1.
ENV_SPECS: dict[str, tuple[str, dict]] = {
    "opi/PucksWorld-v0": (PUCKS_ENTRY_POINT, {}),
    "opi/PucksStack2-v0": (PUCKS_ENTRY_POINT, {"task": "stack", "num_pucks": 2}),
    "opi/PucksStack3-v0": (PUCKS_ENTRY_POINT, {"task": "stack", "num_pucks": 3}),
    "opi/PucksTwoStacks-v0": (PUCKS_ENTRY_POINT, {"task": "two_stacks", "num_pucks": 4}),
    "opi/PucksComponent3-v0": (PUCKS_ENTRY_POINT, {"task": "component", "num_pucks": 3}),
    "opi/PucksStairs3-v0": (PUCKS_ENTRY_POINT, {"task": "stairs", "num_pucks": 3}),
    "opi/GridPucks-v0": ("opi_runner.envs.grid_pucks:GridPucksEnv", {}),
    "opi/BlocksWorld-v0": ("opi_runner.envs.blocks_world:BlocksWorldEnv", {}),
}


def register_envs() -> None:
    """Register every ``opi/`` id once (idempotent)."""
    for env_id, (entry_point, kwargs) in ENV_SPECS.items():
        if env_id not in registry:
            # The envs truncate at 20 steps themselves (SPEC 1), so TimeLimit is not added.
            register(id=env_id, entry_point=entry_point, kwargs=dict(kwargs))


register_envs()
