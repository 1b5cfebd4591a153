"""Frame 0 without a reference pose: a global search of the implant's orientation in both views."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from femtrack_core._checks import as_array
from femtrack_core.transform import SimilarityTransform
from femtrack_core.datasets.jtml.settings import Settings


def splat_iou(points, rotations, translations, projection, target, cell_px: int) -> np.ndarray:
    """IoU of point clouds' projections (as covered cells) with a target region, for many poses.

    Parameters
    ----------
    points : (K, 3) float, mm
        Samples of the model (model frame).
    rotations : (B, 3, 3) float
        Model to world.
    translations : (B, 3) float, mm
    projection : (3, 4) float
        The view's projection matrix.
    target : (H / cell_px, W / cell_px) bool
        The region on the grid of ``cell_px`` x ``cell_px`` pixel cells.
    cell_px : int

    Returns
    -------
    iou : (B,) float
    """
    points = as_array("points", points, (None, 3))
    rotations = as_array("rotations", rotations, (None, 3, 3))
    translations = as_array("translations", translations, (len(rotations), 3))
    projection = as_array("projection", projection, (3, 4))
    target = np.asarray(target, dtype=bool)
    world = np.einsum("bij,kj->bki", rotations, points) + translations[:, None, :]
    homogeneous = world @ projection[:, :3].T + projection[:, 3]
    cells = np.floor((homogeneous[..., :2] / homogeneous[..., 2:] + 0.5) / cell_px).astype(np.int64)
    rows, cols = target.shape
    valid = (cells[..., 0] >= 0) & (cells[..., 0] < cols) & (cells[..., 1] >= 0) & (cells[..., 1] < rows) \
        & (homogeneous[..., 2] > 0)
    batch = np.broadcast_to(np.arange(len(rotations))[:, None], valid.shape)
    covered = np.zeros((len(rotations), rows, cols), dtype=bool)
    covered[batch[valid], cells[..., 1][valid], cells[..., 0][valid]] = True
    intersection = (covered & target).sum(axis=(1, 2))
    union = (covered | target).sum(axis=(1, 2))
    return intersection / np.maximum(union, 1)


@dataclass(frozen=True)
class SearchResult:
    """Outcome of :func:`search_pose`.

    Attributes
    ----------
    pose : SimilarityTransform
        Best STL-frame pose (model to world).
    iou : float
        Its mean IoU over the views at the finest grid.
    candidates : int
        Distinct orientations refined.
    elapsed : float, s
    """

    pose: SimilarityTransform
    iou: float
    candidates: int
    elapsed: float


def search_pose(views, regions, stl_points, position, *, n_rotations: int = Settings.search_rotations,
                seed: int = 0, batch: int = 250, n_candidates: int = 4,
                distinct_deg: float = 20.0) -> SearchResult:
    """A global search of the implant's orientation: best overlap of its projections with the implant regions.

    Uniform random orientations (``n_rotations``) with the STL origin at
    ``position`` are scored by the mean IoU over the views of the projected
    surface samples (covered 8 x 8 px cells) with the regions; the best
    ``n_candidates`` orientations at least ``distinct_deg`` apart are refined
    in all six degrees of freedom by a shrinking random local search on 4 x 4
    px cells (``batch`` trials per step, steps 8, 4, 2, 1, 0.5 deg and half
    as many mm). Nothing here uses a reference rotation.

    Parameters
    ----------
    views : (XRayView, XRayView)
    regions : ((H, W) bool, (H, W) bool)
        The implant's region in each view (:func:`implant_region`).
    stl_points : (K, 3) float, mm
        Samples of the implant's surface, STL frame (8000 of them are used
        for the coarse scores, up to 12000 for the refinement).
    position : (3,) float, mm
        World position of the STL origin to start from.
    n_rotations, seed, batch, n_candidates : int
    distinct_deg : float, deg

    Returns
    -------
    SearchResult
    """
    started = time.perf_counter()
    position = as_array("position", position, (3,))
    stl_points = as_array("stl_points", stl_points, (None, 3))
    rng = np.random.default_rng(seed)
    projections = [view.as_projection_matrix() for view in views]

    def grid(region, cell_px):
        height, width = region.shape
        trimmed = region[:height - height % cell_px, :width - width % cell_px]
        return trimmed.reshape(height // cell_px, cell_px, width // cell_px, cell_px).mean(axis=(1, 3)) > 0.5

    grids = {cell_px: [grid(np.asarray(region, dtype=bool), cell_px) for region in regions] for cell_px in (8, 4)}

    def score(rotations, translations, cell_px, points):
        return np.mean([splat_iou(points, rotations, translations, projection, target, cell_px)
                        for projection, target in zip(projections, grids[cell_px])], axis=0)

    shuffled = stl_points[rng.permutation(len(stl_points))]
    coarse_points, fine_points = shuffled[:8000], shuffled[:12000]
    rotations = Rotation.random(n_rotations, random_state=rng)
    matrices = rotations.as_matrix()
    scores = np.concatenate([score(matrices[i:i + batch], np.broadcast_to(position, (len(matrices[i:i + batch]), 3)),
                                   8, coarse_points) for i in range(0, n_rotations, batch)])
    chosen = []
    for index in np.argsort(-scores):
        if all(np.degrees((rotations[index].inv() * rotations[other]).magnitude()) > distinct_deg for other in chosen):
            chosen.append(index)
        if len(chosen) == n_candidates:
            break
    best_pose, best_score = None, -np.inf
    for index in chosen:
        rotation, translation = rotations[index], position.copy()
        current = score(rotation.as_matrix()[None], translation[None], 4, fine_points)[0]
        for step in (8.0, 4.0, 2.0, 1.0, 0.5):
            trial_rotations = Rotation.from_rotvec(rng.normal(0.0, np.radians(step), (batch, 3))) * rotation
            trial_translations = translation + rng.normal(0.0, step / 2.0, (batch, 3))
            trial = score(trial_rotations.as_matrix(), trial_translations, 4, fine_points)
            if trial.max() > current:
                best = int(np.argmax(trial))
                current, rotation, translation = float(trial[best]), trial_rotations[best], trial_translations[best]
        if current > best_score:
            best_pose, best_score = SimilarityTransform(rotation, translation, 1.0), current
    return SearchResult(best_pose, float(best_score), len(chosen), time.perf_counter() - started)


# ----------------------------------------------------------------- tracking
