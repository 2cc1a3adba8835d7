"""Gymnasium ids of the pile tasks, registered on ``import nfd_taichi``.

    import gymnasium, nfd_taichi
    env = gymnasium.make("nfd_taichi/PileGather-v0")
    env = gymnasium.make("nfd_taichi:nfd_taichi/PileGather-v0")   # imports nfd_taichi itself
    envs = gymnasium.make_vec("nfd_taichi/PileSplit-v0", num_envs=2, vectorization_mode="sync")

Gymnasium 1.x loads no plugin entry points, so an id resolves once ``nfd_taichi`` is
imported, by hand or by the ``module:id`` form. Registering imports neither the env nor
pybullet; ``gymnasium.make`` does. Keyword arguments of ``make`` reach ``PileGymEnv``
(``action_type="start_end"``, ``num_waypoints``, ``env_config``, ...).
"""

from __future__ import annotations

NAMESPACE = "nfd_taichi"
ENTRY_POINT = "nfd_taichi.sim.gym_env:PileGymEnv"
# id (in NAMESPACE) -> PileGymEnv keyword arguments; the settings of the rollout evaluation
ENVS = {
    "PileGather-v0": {"task": "gather", "obstacle": False},
    "PileGatherObstacle-v0": {"task": "gather", "obstacle": True},
    "PileSplit-v0": {"task": "split", "obstacle": False},
    "PileSpread-v0": {"task": "spread", "obstacle": False},
}


def register_envs() -> list[str]:
    """Register every id of ``ENVS`` (again, harmlessly); returns the full ids."""
    import gymnasium

    ids = []
    for name, kwargs in ENVS.items():
        env_id = f"{NAMESPACE}/{name}"
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point=ENTRY_POINT, kwargs=dict(kwargs))
        ids.append(env_id)
    return ids
