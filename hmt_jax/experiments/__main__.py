import sys

from hmt_jax import cli
from hmt_jax.experiments.paper import main

sys.exit(cli.run(main, prog="python -m hmt_jax.experiments"))
