import jax

# nesjax switches x64 on at import; make sure a test that imports jax first sees it too.
jax.config.update("jax_enable_x64", True)
