"""geometry stage of panrecon_jax (docs/data_flow.md)."""
