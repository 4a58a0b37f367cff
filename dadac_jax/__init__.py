"""dadac-jax: Delay-Aware Distributional Actor-Critic in JAX."""

from dadac_jax import delays

__all__ = ["delays"]
__version__ = "0.1.0"
