"""field stage of panrecon_jax (docs/data_flow.md, defaults in docs/method.md)."""
