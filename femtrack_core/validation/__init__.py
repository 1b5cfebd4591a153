"""Validation tooling: DRRs of knee phantoms with known femur poses, and the measures of the paper.

Not needed to track: the library (``femtrack_core``'s top level) does not
import it. ``drr`` renders radiographs from volumes, ``phantom`` voxelises a
knee from the LLP26 meshes, ``protocol`` records the paper's sequences,
``simulate`` renders silhouette-only test scenes, ``evaluation`` computes the
pose errors and statistics, ``report`` writes the benchmark report.
"""
