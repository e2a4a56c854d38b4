"""float64 for the solver and the gradient checks (DESIGN.md: at the entry points, not on import)."""
import jax

jax.config.update("jax_enable_x64", True)
