"""dpjax: diffusion policies in JAX, evaluated in batched MuJoCo MJX rollouts."""
