import sys

from hmt_jax import cli
from hmt_jax.sim.runner import main

if __name__ == "__main__":
    sys.exit(cli.run(main, prog="python -m hmt_jax.sim"))
