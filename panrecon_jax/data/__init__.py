"""data stage of panrecon_jax (docs/conventions.md)."""
