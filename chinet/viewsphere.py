"""Stage 1's discretised attitude: viewsphere cells and a balanced sampling plan."""

from __future__ import annotations

import numpy as np


def viewing_directions(T_ct: np.ndarray) -> np.ndarray:
    """(N, 3) unit vectors from the target to the camera, in the target frame."""
    c = -np.einsum("nji,nj->ni", T_ct[:, :3, :3], T_ct[:, :3, 3])
    return c / np.linalg.norm(c, axis=1, keepdims=True)


def viewsphere_cells(T_ct: np.ndarray, az_step_deg: float, el_step_deg: float) -> np.ndarray:
    """(N,) raw cell index (elevation row x azimuth column) of each pose's viewing
    direction on the target-centred sphere."""
    d = viewing_directions(T_ct)
    az = np.degrees(np.arctan2(d[:, 1], d[:, 0])) % 360.0
    el = np.degrees(np.arcsin(np.clip(d[:, 2], -1, 1))) + 90.0
    n_az = int(np.ceil(360.0 / az_step_deg))
    n_el = int(np.ceil(180.0 / el_step_deg))
    return np.minimum(el // el_step_deg, n_el - 1).astype(int) * n_az + \
        np.minimum(az // az_step_deg, n_az - 1).astype(int)


def balanced_plan(T_ct: np.ndarray, total: int, az_step_deg: float, el_step_deg: float,
                  depth_bins: int, rng: np.random.Generator
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The paper's Stage 1 set: drop empty cells; per cell, sample total/K frames equally
    over the depth bins that hold observations of it (with replacement when short).

    Returns (frame indices (total',), dense class labels (total',), raw cell of each class).
    """
    raw = viewsphere_cells(T_ct, az_step_deg, el_step_deg)
    classes = np.unique(raw)
    label_of = {c: i for i, c in enumerate(classes)}
    rng_depth = np.linalg.norm(T_ct[:, :3, 3], axis=1)
    edges = np.linspace(rng_depth.min(), rng_depth.max() + 1e-9, depth_bins + 1)
    dbin = np.clip(np.searchsorted(edges, rng_depth, side="right") - 1, 0, depth_bins - 1)
    per_class = max(1, total // len(classes))
    idx, labels = [], []
    for c in classes:
        members = np.flatnonzero(raw == c)
        bins = np.unique(dbin[members])
        for k, b in enumerate(bins):
            pool = members[dbin[members] == b]
            n = per_class // len(bins) + (1 if k < per_class % len(bins) else 0)
            idx.append(rng.choice(pool, n, replace=len(pool) < n))
            labels.append(np.full(n, label_of[c]))
    return np.concatenate(idx), np.concatenate(labels), classes
