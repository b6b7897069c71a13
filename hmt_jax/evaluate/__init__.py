"""Evaluation of trained networks: a run's checkpoints (``trained``, what ``evaluate.py``
calls), a pretrained weights file (``pretrained``, ``evaluate.py --weights``), and why a model
fails (``diagnose``, ``python -m hmt_jax.evaluate.diagnose``)."""
