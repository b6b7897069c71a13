"""The robot side: jax, numpy and OpenCV only. ``predictor.GraspPredictor`` (an exported
model's grasps in pixels and metres), ``planning.GraspPlanner`` (which of them the hand can
execute), ``inference`` (the function the exports trace), ``export`` and ``export_onnx``
(``python -m hmt_jax.deploy.export``). ``from hmt_jax import GraspPredictor`` is the entry."""
