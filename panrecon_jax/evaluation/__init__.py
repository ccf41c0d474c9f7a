"""evaluation stage of panrecon_jax (docs/data_flow.md, metrics in docs/method.md)."""
