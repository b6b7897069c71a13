"""Grids of runs as tables: the paper's tables (``paper``: ``python -m hmt_jax.experiments
TABLE``) and policies x scenarios of the physics benchmark (``sim_tables``: ``python -m
hmt_jax.experiments sim``)."""
