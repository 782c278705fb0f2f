"""Gymnasium environments ``activegeo/ActiveGeo-v0`` over the episode engine.

``gym.make(ENV_ID, data=DIR, localizer=RUN, ...)`` builds one env from paths (or from
objects: ``localizer=``, ``cache=``, ``episodes=``, ``prompt=``, ``sat_px=``);
``gym.make_vec(ENV_ID, num_envs=N, ...)`` builds :class:`ActiveGeoVectorEnv`, N envs stepped
together by the batched engine.
"""

from gymnasium.envs.registration import register, registry

from activegeo.env.gym_env import ActiveGeoEnv
from activegeo.env.vector_env import ActiveGeoVectorEnv

ENV_ID = "activegeo/ActiveGeo-v0"

if ENV_ID not in registry:
    register(id=ENV_ID, entry_point="activegeo.env.gym_env:make_env",
             vector_entry_point="activegeo.env.vector_env:make_vector_env")

__all__ = ["ENV_ID", "ActiveGeoEnv", "ActiveGeoVectorEnv"]
