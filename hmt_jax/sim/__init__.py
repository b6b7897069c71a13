"""A PyBullet grasping benchmark: predicted grasps executed on real object meshes.

    python -m hmt_jax.sim --scenario isolated --objects-dir ../shared/data/ycb_objects \\
        --policy analytic --trials 20 --seed 0 --out runs/sim/isolated_ycb_analytic
    python -m hmt_jax.sim --scenario light --policy runs/synthetic_grasp --scenes 10

Scenes (``isolated``, ``light`` / ``moderate`` / ``heavy`` clutter, ``packed``, ``pile``)
of the ``pybullet`` objects or any folder of ``<name>/model.urdf`` objects are photographed
by an overhead RGB-D camera; the policy's grasp is executed by a free-floating Panda hand
(approach along the camera axis, force-controlled close, lift and hold), and the table is
cleared until it is empty or ``--max-failures`` attempts in a row fail. ``--out DIR`` writes
``DIR/results.json`` (summary, per-object rates, every attempt with its failure cause,
configuration, timings) and prints the table; docs/sim.md describes the protocol.

Modules: ``scenes`` (object sets, scene construction), ``camera`` (intrinsics, rendering),
``gripper`` (the hand and one grasp's execution), ``policies`` (random, analytic, networks
through ``hmt_jax.deploy.predictor.GraspPredictor``), ``runner`` (the loop, workers, outputs, CLI);
the tables of ``python -m hmt_jax.experiments sim`` are ``hmt_jax.experiments.sim_tables``.
Needs the ``sim`` extra (pybullet).
"""
