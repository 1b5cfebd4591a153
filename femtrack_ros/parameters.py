"""The node's parameters: names, defaults, descriptions, ranges, and their validation into :class:`NodeConfig`.

One definition shared by the live node (declared as ROS parameters) and
``femtrack track`` (``-p NAME:=VALUE`` overrides), so both accept the same
names and values.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from rcl_interfaces.msg import FloatingPointRange, IntegerRange

from femtrack_core.imaging import FIELD_OF_VIEW_RULES, POLARITIES
from femtrack_core.ssm import MESH_SUFFIXES
from femtrack_core.tracker import MODES, TrackerConfig
from femtrack_core.tracker_config import SIDE_RULES, SILHOUETTE_RULES
from femtrack_ros import topics


@dataclass(frozen=True)
class NodeConfig:
    """The node's parameters, validated (see :data:`PARAMETERS` for their meaning)."""

    mode: str
    model_path: str
    seed: int
    sync_slop: float
    sync_queue_size: int
    image_qos: str
    calibration_type: str
    calibration_durability: str
    camera_info_pixel_spacing: float
    band_px: float
    edge_sigma_px: float
    edge_low_threshold: float
    edge_high_threshold: float
    lost_residual_mm: float
    min_support: float
    max_pending_frames: int
    publish_overlays: bool
    world_frame: str
    image_polarity: str = "auto"
    field_of_view: str = "auto"
    side: str = "auto"
    model_landmarks: str = ""
    silhouette: str = "all"

    def __post_init__(self):
        choices = {"mode": MODES, "image_qos": tuple(topics.IMAGE_QOS_CHOICES),
                   "calibration_type": ("xray", "camera_info"),
                   "calibration_durability": ("transient_local", "volatile"),
                   "image_polarity": POLARITIES, "side": SIDE_RULES, "silhouette": SILHOUETTE_RULES}
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name}: expected one of {list(allowed)}, got {getattr(self, name)!r}")
        if self.model_path and not Path(self.model_path).is_file():
            raise ValueError(f"model_path: expected an existing .npz model or .stl/.ply/.obj mesh file, "
                             f"got {self.model_path!r}")
        is_mesh = Path(self.model_path).suffix.lower() in MESH_SUFFIXES
        if is_mesh and not self.model_landmarks:
            raise ValueError(f"model_landmarks: a mesh model_path ({self.model_path!r}) needs its landmarks "
                             "(YAML name: [x, y, z] mm in the mesh's coordinates), got none")
        if self.model_landmarks and not is_mesh:
            raise ValueError(f"model_landmarks: only for a mesh model_path (.stl, .ply, .obj), got "
                             f"{self.model_landmarks!r} with model_path {self.model_path!r}")
        if self.model_landmarks and not Path(self.model_landmarks).is_file():
            raise ValueError(f"model_landmarks: expected an existing YAML file, got {self.model_landmarks!r}")
        field_of_view_masks(self.field_of_view)
        if self.edge_high_threshold < self.edge_low_threshold:
            raise ValueError(f"edge_high_threshold: expected >= edge_low_threshold={self.edge_low_threshold}, "
                             f"got {self.edge_high_threshold}")
        if not self.world_frame:
            raise ValueError("world_frame: expected a non-empty frame id")

    def tracker_config(self) -> TrackerConfig:
        masks = field_of_view_masks(self.field_of_view)
        return TrackerConfig(mode=self.mode, seed=self.seed, band_px=self.band_px,
                             edge_sigma_px=self.edge_sigma_px, edge_low_threshold=self.edge_low_threshold,
                             edge_high_threshold=self.edge_high_threshold, lost_residual_mm=self.lost_residual_mm,
                             min_support=self.min_support, image_polarity=self.image_polarity,
                             field_of_view="none" if masks else self.field_of_view, side=self.side,
                             silhouette=self.silhouette)


def field_of_view_masks(value: str) -> tuple:
    """The two mask files of a ``field_of_view`` value ``"MASK_A,MASK_B"``; ``()`` for ``auto`` / ``none``.

    Raises
    ------
    ValueError
        If the value is neither a rule nor two existing files.
    """
    if value in FIELD_OF_VIEW_RULES:
        return ()
    paths = tuple(part.strip() for part in value.split(","))
    if len(paths) != 2 or not all(Path(path).is_file() for path in paths):
        raise ValueError(f"field_of_view: expected {' or '.join(FIELD_OF_VIEW_RULES)} or two existing mask image "
                         f"files 'MASK_A,MASK_B' (view a, view b; non-zero = exposed), got {value!r}")
    return paths


def _floats(low, high, step=0.0):
    return {"floating_point_range": [FloatingPointRange(from_value=low, to_value=high, step=step)]}


def _ints(low, high):
    return {"integer_range": [IntegerRange(from_value=low, to_value=high, step=1)]}


#: name -> (default, description, range keywords of ParameterDescriptor)
PARAMETERS = {
    "mode": ("default", "Tracking mode: 'default' (fast local refinement, GA at t = 0 and on loss) or "
             "'paper' (the published GA every frame)", {}),
    "model_path": ("", "Shape model (.npz written by femtrack_core.datasets.build_ssm), or a surface mesh "
                   "(.stl, .ply, .obj, mm) of a known shape with model_landmarks; empty: the embedded default", {}),
    "seed": (0, "Seed of the GA's random generator (same seed, same input: same poses)", _ints(0, 2 ** 31 - 1)),
    "sync_slop": (0.01, "Largest stamp difference of the two views' images in a pair, s", _floats(0.0, 10.0)),
    "sync_queue_size": (10, "Unpaired images kept per view while waiting for the other view", _ints(1, 1000)),
    "image_qos": ("sensor_data", "QoS of the image subscriptions: 'sensor_data' (best effort) or 'reliable'", {}),
    "calibration_type": ("xray", "Calibration messages: 'xray' (femtrack/XRayCalibration) or 'camera_info' "
                         "(sensor_msgs/CameraInfo, p in the world frame; see the README)", {}),
    "calibration_durability": ("transient_local", "Durability of the calibration subscriptions: "
                               "'transient_local' (latched calibrations) or 'volatile'", {}),
    "camera_info_pixel_spacing": (0.0003, "Detector pitch for camera_info calibrations, m", _floats(1e-6, 0.01)),
    "band_px": (25.0, "Edges are kept within this distance of the predicted silhouette, px", _floats(1.0, 500.0)),
    "edge_sigma_px": (2.0, "Canny smoothing, px", _floats(0.1, 20.0)),
    "edge_low_threshold": (0.02, "Canny low hysteresis threshold (image scaled to [0, 1])", _floats(0.0, 1.0)),
    "edge_high_threshold": (0.05, "Canny high hysteresis threshold (image scaled to [0, 1])", _floats(0.0, 1.0)),
    "lost_residual_mm": (1.5, "A frame is lost if the median silhouette-to-contour distance stays above this "
                         "after the global search, mm", _floats(0.01, 100.0)),
    "min_support": (0.4, "A frame is lost if less than this fraction of the model's silhouette has an image "
                    "edge within 8 px (lower it for implants, whose inner folds show no edge)", _floats(0.0, 1.0)),
    "max_pending_frames": (100, "Paired frames waiting for the tracker before new ones are refused "
                           "(each refused frame still gets a LOST state)", _ints(1, 100000)),
    "publish_overlays": (False, "Publish overlay images (X-ray, contour green, silhouette red): for inspection; "
                         "about 8 ms and 6 MB per 1024^2 frame", {}),
    "world_frame": ("world", "frame_id of poses, the mesh and the calibrations' geometry", {}),
    "image_polarity": ("auto", "How the images show bone: 'auto' (decided per view at initialisation), 'bright' "
                       "(bone bright, as DRRs) or 'dark' (bone dark, the usual fluoroscopy display)", {}),
    "field_of_view": ("auto", "Where edges are taken: 'auto' (inside the detected image-intensifier disc or "
                      "collimated rectangle), 'none' (the whole image) or 'MASK_A,MASK_B' (mask image files, "
                      "non-zero = exposed)", {}),
    "side": ("auto", "The knee: 'auto' (decided from the landmarks at initialisation), 'left' or 'right' "
             "(the shape model is mirrored for the other knee)", {}),
    "model_landmarks": ("", "For a mesh model_path (.stl, .ply, .obj): YAML of its landmarks, name: [x, y, z] mm "
                        "in the mesh's coordinates", {}),
    "silhouette": ("all", "Contour edges fitted in default mode: 'all' (bone) or 'outer' (only the outer outline: "
                   "solid implants show no folds inside their shadow)", {}),
    "autostart": (True, "Configure and activate at start-up (otherwise wait for lifecycle transitions)", {}),
}


def default_config(**values) -> NodeConfig:
    """The node's default parameters, with some replaced (``default_config(mode="paper")``)."""
    defaults = {name: default for name, (default, _, _) in PARAMETERS.items() if name != "autostart"}
    unknown = sorted(set(values) - set(defaults))
    if unknown:
        raise ValueError(f"{unknown[0]}: not a parameter; expected one of {sorted(defaults)}")
    return NodeConfig(**{**defaults, **values})


def config_from_overrides(overrides) -> NodeConfig:
    """The node's default parameters with ``NAME:=VALUE`` overrides (typed like the defaults)."""
    values = {name: default for name, (default, _, _) in PARAMETERS.items() if name != "autostart"}
    for override in overrides:
        name, separator, text = override.partition(":=")
        if not separator or name not in values:
            raise ValueError(f"--param: expected NAME:=VALUE with NAME one of {sorted(values)}, got {override!r}")
        default = values[name]
        if isinstance(default, bool):
            if text.lower() not in ("true", "false"):
                raise ValueError(f"--param {name}: expected true or false, got {text!r}")
            values[name] = text.lower() == "true"
        else:
            try:
                values[name] = type(default)(text)
            except ValueError:
                raise ValueError(f"--param {name}: expected a {type(default).__name__}, got {text!r}") from None
    return NodeConfig(**values)
