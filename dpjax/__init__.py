"""dpjax: diffusion policies in JAX, evaluated in batched MuJoCo MJX rollouts."""
from dpjax import xla_cpu as _xla_cpu  # noqa: F401  (XLA:CPU flags, before anything compiles)
