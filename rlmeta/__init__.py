"""rlmeta: learning how long model rollouts should be, in pure JAX.

Submodules: `rlmeta.envs` (perturbable MountainCar and Acrobot).
"""

from rlmeta import envs

__version__ = "0.1.0"
__all__ = ["envs", "__version__"]
