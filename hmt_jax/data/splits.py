"""Train / validation index splits: image-wise, object-wise, k-fold; deterministic per seed.

- ``image``: a seeded permutation of the records; k-fold takes fold ``k`` of ``K`` equal
  contiguous chunks (``np.array_split``) of it as validation, otherwise the last
  ``val_fraction`` of it (Jacquard's 90/10: ``val_fraction=0.1``).
- ``object``: the same over the distinct group ids (the object id; OCID-Grasp's sequence),
  so no group has images on both sides. With ``folds=1`` the validation side gets
  ``round(val_fraction * groups)`` groups (at least one), which need not be exactly
  ``val_fraction`` of the images.

Every split returns sorted record indices and a report (counts per side, groups, seed) for
logs and ``report.json``.
"""

from __future__ import annotations

import numpy as np

from hmt_jax.config import SPLITS as SPLIT_KINDS


def _take(perm: np.ndarray, folds: int, fold: int, val_fraction: float) -> tuple:
    if folds > 1:
        chunks = np.array_split(perm, folds)
        val = chunks[fold]
        train = np.concatenate([c for i, c in enumerate(chunks) if i != fold])
    else:
        n_val = int(round(val_fraction * len(perm)))
        n_val = min(max(n_val, 1), len(perm) - 1)
        train, val = perm[: len(perm) - n_val], perm[len(perm) - n_val :]
    return train, val


def split_indices(
    num_examples: int,
    kind: str = "image",
    *,
    groups=None,
    folds: int = 1,
    fold: int = 0,
    val_fraction: float = 0.1,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, dict]:
    """-> (train_indices, val_indices, report). ``groups`` (num_examples,) ints for ``object``."""
    if kind not in SPLIT_KINDS:
        raise ValueError(f"split {kind!r}: choose from {SPLIT_KINDS}")
    if folds < 1 or not 0 <= fold < folds:
        raise ValueError(f"fold {fold} of {folds}: need folds >= 1 and 0 <= fold < folds")
    if folds == 1 and not 0.0 < val_fraction < 1.0:
        raise ValueError(f"val_fraction {val_fraction}: must be in (0, 1)")
    if num_examples < 2:
        raise ValueError(f"cannot split {num_examples} example(s) into train and validation")
    rng = np.random.default_rng(seed)
    report = {
        "kind": kind,
        "seed": seed,
        "folds": folds,
        "fold": fold if folds > 1 else None,
        "num_examples": num_examples,
    }
    if folds == 1:
        report["val_fraction"] = val_fraction
    if kind == "image":
        if folds > num_examples:
            raise ValueError(f"{folds} folds but only {num_examples} examples")
        train, val = _take(rng.permutation(num_examples), folds, fold, val_fraction)
    else:
        if groups is None:
            raise ValueError("an object-wise split needs the group (object) id of every example")
        groups = np.asarray(groups)
        if groups.shape != (num_examples,):
            raise ValueError(f"groups has shape {groups.shape}, expected ({num_examples},)")
        unknown = int((groups < 0).sum())
        if unknown:
            raise ValueError(
                f"{unknown} of {num_examples} examples have no object id (-1); an object-wise "
                "split needs them all (see docs/datasets.md for where each dataset's ids come from)"
            )
        uniq = np.unique(groups)
        if len(uniq) < max(folds, 2):
            raise ValueError(f"{len(uniq)} distinct objects: too few for {max(folds, 2)} parts")
        g_train, g_val = _take(rng.permutation(uniq), folds, fold, val_fraction)
        in_val = np.isin(groups, g_val)
        train, val = np.flatnonzero(~in_val), np.flatnonzero(in_val)
        report.update(train_groups=len(g_train), val_groups=len(g_val), groups=len(uniq))
    train, val = np.sort(train), np.sort(val)
    report.update(train=len(train), val=len(val))
    return train, val, report
