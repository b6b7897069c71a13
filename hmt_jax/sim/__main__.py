import sys

from hmt_jax.sim.runner import main

if __name__ == "__main__":
    sys.exit(main())
