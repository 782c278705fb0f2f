"""Gymnasium environment ``activegeo/ActiveGeo-v0`` over the episode engine."""

from gymnasium.envs.registration import register, registry

from activegeo.env.gym_env import ActiveGeoEnv

ENV_ID = "activegeo/ActiveGeo-v0"

if ENV_ID not in registry:
    register(id=ENV_ID, entry_point="activegeo.env.gym_env:ActiveGeoEnv")

__all__ = ["ENV_ID", "ActiveGeoEnv"]
