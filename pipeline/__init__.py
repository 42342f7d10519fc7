"""The run: config, the Ray Data plan, resume, atomic shard writing, the run summary. Only here is Ray.

Ray reads RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER when it is first imported, so the loopback settings are put
in the environment here, before any module of this package imports ray.
"""

from pipeline.ray_runtime import loopback_env

loopback_env()
