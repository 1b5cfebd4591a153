"""The stated parameters of ``python -m femtrack_core.datasets.jtml`` and its default folders."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


from femtrack_core._checks import positive, positive_int


#: Default report folder, under the current directory (``make jtml`` writes to ``docs/jtml``).
DEFAULT_OUTPUT_DIR = Path("out") / "jtml"
MODES = ("default", "paper")
POLARITIES = ("dark", "bright")


@dataclass(frozen=True)
class Settings:
    """The stated parameters of the command (``--help`` names them).

    Attributes
    ----------
    polarity : {"dark", "bright"}
        Brightness of the implant on the radiographs; ``"dark"`` inverts the
        images (``max - image``) before tracking.
    mesh_faces : int
        Triangles of the decimated implant mesh.
    fov_threshold : float, grey level
        Pixels brighter than this belong to the exposed field of view.
    fov_margin_px : float, px
        The fitted field-of-view circle is shrunk by this much.
    level_fraction : float
        :func:`level_threshold`: the implant's region is darker than its grey
        level plus this fraction of the step to its surroundings' (low: the
        region must not leak into dark bone next to the metal; the outline
        moves inwards by only a pixel or two, well inside ``outline_width_px``).
    level_margin_px, level_ring_px : float, px
        :func:`level_threshold`: the implant's grey level is the median
        inside the predicted projection eroded by ``level_margin_px``, the
        surroundings' the median of the ring ``level_margin_px`` to
        ``level_margin_px + level_ring_px`` outside it.
    search_radius_px : float, px
        Frame 0's global search: the implant region is the dark component
        overlapping most a disc of this radius around the projected seed
        position, dark meaning below Otsu's threshold of the disc's pixels.
    outline_width_px : float, px
        Edges are kept within this distance of that region's outline.
    min_support : float
        The tracker's ``min_support`` (module docstring).
    search_rotations : int
        Orientations of the global search at frame 0 (:func:`search_pose`).
    seed : int
        Seed of the global search and of the tracker's GA.
    """

    polarity: str = "dark"
    mesh_faces: int = 12000
    fov_threshold: float = 10.0
    fov_margin_px: float = 10.0
    level_fraction: float = 0.25
    level_margin_px: float = 3.0
    level_ring_px: float = 8.0
    search_radius_px: float = 100.0
    outline_width_px: float = 5.0
    min_support: float = 0.1
    search_rotations: int = 20000
    seed: int = 0

    def __post_init__(self):
        if self.polarity not in POLARITIES:
            raise ValueError(f"polarity: expected one of {POLARITIES}, got {self.polarity!r}")
        positive_int("mesh_faces", self.mesh_faces)
        positive("fov_threshold", self.fov_threshold)
        if not self.fov_margin_px >= 0:
            raise ValueError(f"fov_margin_px: expected a number >= 0, got {self.fov_margin_px!r}")
        if not 0.0 < self.level_fraction < 1.0:
            raise ValueError(f"level_fraction: expected a number in (0, 1), got {self.level_fraction!r}")
        if not self.level_margin_px >= 0:
            raise ValueError(f"level_margin_px: expected a number >= 0, got {self.level_margin_px!r}")
        positive("level_ring_px", self.level_ring_px)
        positive("search_radius_px", self.search_radius_px)
        positive("outline_width_px", self.outline_width_px)
        if not 0.0 <= self.min_support <= 1.0:
            raise ValueError(f"min_support: expected a number in [0, 1], got {self.min_support!r}")
        positive_int("search_rotations", self.search_rotations)
