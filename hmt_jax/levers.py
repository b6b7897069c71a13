"""The training levers of docs/results.md ("Training levers") as named presets of the config.

Each lever is a set of flat settings on one fixed base, the embedded default before those
measurements (``BASE``: ``synthetic_grasp`` light, ``small`` HMT, RGB-D, Adam 1e-3 with warm-up
and cosine decay, batch 8, 6 rounds of 50 steps, plain mean smooth L1, the protocol's zoom
U[0.5, 1]); a lever's name says what it changes. ``lever_config(name, seed)`` is its Config::

    from hmt_jax.levers import lever_config
    cfg = lever_config("positive_nozoom_b4", seed=1)   # a row of the levers table

``benchmarks/train_levers.py`` trains them and writes the table; ``d4e1_b2x1600_ww5_slack`` is
the embedded default exactly (a test keeps the two equal).
"""

from __future__ import annotations

from hmt_jax.config import Config

# The embedded default before the lever measurements (docs/results.md).
BASE = dict(
    dataset="synthetic_grasp",
    model="hmt",
    preset="small",
    lr=1e-3,
    lr_schedule="cosine",
    batch_size=8,
    epochs=6,
    max_steps_per_epoch=50,
    loss="mean",
    zoom=None,
)
_P = dict(loss="positive", zoom=(1.0, 1.0))  # the two changes of the first diagnosis
_B4 = dict(**_P, batch_size=4, max_steps_per_epoch=100)  # the same images in twice the steps
_D4E1 = dict(_B4, epochs=5, max_steps_per_epoch=160, d_state=4, ssm_expand=1)
_WW5 = dict(_D4E1, batch_size=2, max_steps_per_epoch=320, width_weight=5.0)
LEVERS: dict[str, dict] = {
    "reference": {},
    "positive": dict(loss="positive"),
    "nozoom": dict(zoom=(1.0, 1.0)),
    "positive_nozoom": _P,
    "reference_12r": dict(epochs=12),
    "positive_12r": dict(loss="positive", epochs=12),
    "positive_nozoom_b4": _B4,  # the default of the first lever measurements
    "positive_nozoom_b4_ggcnn2": dict(**_B4, model="ggcnn2"),
    # what a cheaper step buys: d_state 4 and expand 1 make a small step 40% cheaper
    # (benchmarks/model_bench.py --breakdown), spent on more steps of the same batch; the
    # default of 2026-12-18 trained exactly this (800 steps), validated every 160 steps
    "positive_nozoom_b4_8r_d4e1": dict(**_B4, epochs=8, d_state=4, ssm_expand=1),
    "positive_nozoom_b4_8r": dict(**_B4, epochs=8),
    # The default's recipe of before the width weight (python train.py of 2026-12-18: 5 rounds
    # of 160 steps of 4, the cheaper SSM), then what a heavier width loss and smaller steps do
    # to it; then 12 rounds of it, its quality target drawn from the openings, and its grasps
    # ordered by quality x slack (the embedded default's "d4e1_b2x1600_ww5_slack" exactly)
    "d4e1_b4x800": _D4E1,
    "d4e1_b4x800_ww5": dict(_D4E1, width_weight=5.0),
    "d4e1_b2x1200_ww5": dict(_D4E1, batch_size=2, max_steps_per_epoch=240, width_weight=5.0),
    "d4e1_b2x1600_ww5": _WW5,
    "d4e1_b2x1600_ww5_12r": dict(_WW5, epochs=12),
    "d4e1_b2x1600_ww5_qopen": dict(_WW5, quality_target="opening"),
    "d4e1_b2x1600_ww5_qopen_12r": dict(_WW5, quality_target="opening", epochs=12),
    "d4e1_b2x1600_ww5_slack": dict(_WW5, rank="slack"),
    "d4e1_b2x1600_ww5_slack_12r": dict(_WW5, rank="slack", epochs=12),
    "positive_nozoom_b4_grconvnet": dict(**_B4, model="grconvnet"),
    "positive_nozoom_12r": dict(**_P, epochs=12),
    "positive_zoom75_12r": dict(loss="positive", zoom=(0.75, 1.0), epochs=12),
    "positive_nozoom_12r_lr2e-3": dict(**_P, epochs=12, lr=2e-3),
    "positive_nozoom_12r_lr5e-4": dict(**_P, epochs=12, lr=5e-4),
    "positive_nozoom_12r_constant": dict(**_P, epochs=12, lr_schedule="constant"),
    "positive_nozoom_12r_b16": dict(**_P, epochs=12, batch_size=16, max_steps_per_epoch=25),
    "positive_nozoom_12r_fresh": dict(**_P, epochs=12, train_scenes=4800),
    "positive_nozoom_12r_tiny224": dict(**_P, epochs=12, preset="tiny", image_size=224),
    "positive_nozoom_12r_grconvnet": dict(**_P, epochs=12, model="grconvnet"),
    "positive_nozoom_12r_ggcnn2": dict(**_P, epochs=12, model="ggcnn2"),
    "positive_nozoom_12r_lr2e-3_ggcnn2": dict(**_P, epochs=12, lr=2e-3, model="ggcnn2"),
    "positive_nozoom_12r_lr2e-3_grconvnet": dict(**_P, epochs=12, lr=2e-3, model="grconvnet"),
    "reference_grconvnet": dict(model="grconvnet"),
    "reference_ggcnn2": dict(model="ggcnn2"),
}


def lever_config(name: str, seed: int) -> Config:
    if name not in LEVERS:
        raise ValueError(f"--levers {name!r}: choose from {sorted(LEVERS)}")
    return Config.create(**{**BASE, **LEVERS[name], "seed": seed})
