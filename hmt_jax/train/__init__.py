"""Training: the loop (``trainer.train_and_evaluate``), the network and optimiser built from a
``Config`` (``state``), checkpoints and what keeps them safe (``checkpoints``), and one run per
workdir (``workdir``)."""
