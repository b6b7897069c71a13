"""Networks: Swin, DoubleConv and VMamba SS2D/VSS blocks (each with a torch state_dict import),
the HMT-Grasp network and its loss.

- ``swin``: ``window_partition``/``window_reverse``, ``WindowAttention``,
  ``SwinTransformerBlock``, ``PatchMerging``.
- ``conv``: torch-exact ``BatchNorm``, ``DoubleConv``, ``ConvBNAct``.
- ``vmamba``: ``SS2D`` (scan through ``hmt_jax.ops.selective_scan``), ``VSSBlock``.
- ``hmt``: ``HMTConfig`` (presets paper / small / tiny, ablation switches) and ``HMT``.
- ``loss``: ``grasp_loss`` / ``grasp_loss_terms`` (smooth L1 on the four maps).
- ``summary``: ``python -m hmt_jax.models.summary`` (parameters and FLOPs per stage).
- ``grconvnet``: the baselines ``GRConvNet`` (with the reference's ``state_dict`` import,
  ``load_torch_grconvnet``; weights files: ``hmt_jax.models.weights``) and ``GGCNN2``.
"""

from hmt_jax.models.hmt import HMT, PRESETS, HMTConfig
from hmt_jax.models.loss import grasp_loss, grasp_loss_terms

__all__ = ["HMT", "PRESETS", "HMTConfig", "grasp_loss", "grasp_loss_terms"]
