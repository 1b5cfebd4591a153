"""The node's parameters: one declarative table, and everything derived from it.

Each parameter is one :class:`Spec` in :data:`SPECS` (name, default and with it
the type, description, allowed values or range, whether it can change while
the node runs). From that table come

* the ROS parameter descriptors of the node (:meth:`Spec.descriptor`: type,
  description, range, ``read_only`` for what cannot change at run time);
* the validation of every value, shared by the node and ``femtrack track``
  (:meth:`Spec.coerce` and :class:`NodeConfig`): the same names, types, ranges
  and messages (``parameter 'band_px': got -5.0, expected a number in [1, 500] (px)``),
  integers accepted for doubles;
* :class:`NodeConfig`, the validated values (a frozen dataclass with one field
  per parameter), and :meth:`NodeConfig.tracker_config`;
* the ``NAME:=VALUE`` and ``--params-file`` parsing of ``femtrack track``
  (:func:`config_from_overrides`), which reads values as rcl does (YAML scalars)
  and params files as rcl matches them to a node (:func:`params_file_values`);
* ``femtrack_node.yaml`` (:func:`params_file_text`) and the parameter list of
  ``femtrack node --help``.

Adding a parameter is adding one :class:`Spec`.
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass, make_dataclass
from pathlib import Path
from typing import Callable

import yaml
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

from femtrack_core.imaging import FIELD_OF_VIEW_RULES, POLARITIES
from femtrack_core.ssm import MESH_SUFFIXES
from femtrack_core.tracker import MODES, TrackerConfig
from femtrack_core.tracker_config import INITIALISATION_RULES, SIDE_RULES, SILHOUETTE_RULES
from femtrack_ros.topics import DEFAULT_NAMESPACE, IMAGE_QOS_CHOICES, NODE_NAME

#: ``queue_policy`` values: keep the newest pair only, or every pair in order.
QUEUE_POLICIES = ("latest", "all")


class ParameterError(ValueError):
    """A parameter value is refused; the message names the parameter, the value and what is allowed."""


def _model_file(value: str) -> bool:
    return not value or Path(value).is_file()


def _frame_id(value: str) -> bool:
    return bool(value.strip())


def _landmarks_file(value: str) -> bool:
    return not value or Path(value).is_file()


def _field_of_view(value: str) -> bool:
    try:
        field_of_view_masks(value)
    except ValueError:
        return False
    return True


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
                         f"files 'MASK_A,MASK_B', got {value!r}")
    return paths


@dataclass(frozen=True)
class Spec:
    """One parameter of the node.

    Attributes
    ----------
    name : str
    default : bool, int, float or str
        Also fixes the type (an integer is accepted where the default is a float).
    description : str
        One sentence (ends up in the descriptor, the params file and ``--help``).
    choices : tuple of str
        Allowed values of a string parameter (empty: any).
    low, high : float, optional
        Inclusive range of a number.
    unit : str
        Unit of a number, for messages.
    live : bool
        True: the node applies a change at run time, from the next frame;
        False: read-only once the node started (the descriptor says so).
    tracker : bool
        The value is the :class:`~femtrack_core.tracker.TrackerConfig` field of the same name.
    in_config : bool
        Part of :class:`NodeConfig` (``autostart`` is only read at start-up).
    check : callable, optional
        ``check(value) -> bool``, for rules that choices and ranges cannot say.
    expects : str
        What ``check`` accepts, in words.
    """

    name: str
    default: bool | int | float | str
    description: str
    choices: tuple = ()
    low: float | None = None
    high: float | None = None
    unit: str = ""
    live: bool = False
    tracker: bool = False
    in_config: bool = True
    check: Callable[[object], bool] | None = None
    expects: str = ""

    @property
    def type(self) -> type:
        return type(self.default)

    def allowed(self) -> str:
        """What the parameter accepts, in words (for messages and ``--help``)."""
        unit = f" ({self.unit})" if self.unit else ""
        if self.expects:
            return self.expects
        if self.type is bool:
            return "true or false"
        if self.choices:
            return "one of " + ", ".join(repr(c) for c in self.choices)
        if self.type in (int, float):
            kind = "an integer" if self.type is int else "a number"
            if self.low is not None and self.high is not None:
                return f"{kind} in [{self.low:{'d' if self.type is int else 'g'}}, " \
                       f"{self.high:{'d' if self.type is int else 'g'}}]{unit}"
            return f"{kind}{unit}"
        return "a string"

    def coerce(self, value):
        """``value`` checked and typed (an int for a float becomes a float); ParameterError otherwise."""
        def refuse(expected: str):
            kind = type(value).__name__.replace("str", "string")
            raise ParameterError(f"parameter '{self.name}': got {value!r} (a {kind}), expected {expected}")

        if self.type is bool:
            if not isinstance(value, bool):
                refuse(self.allowed())
        elif self.type is int:
            if isinstance(value, bool) or not isinstance(value, int):
                refuse(self.allowed())
        elif self.type is float:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                refuse(self.allowed())
            value = float(value)
        elif not isinstance(value, str):
            refuse(self.allowed())
        if ((self.choices and value not in self.choices) or (self.low is not None and not self.low <= value <= self.high)
                or (self.check is not None and not self.check(value))):
            raise ParameterError(f"parameter '{self.name}': got {value!r}, expected {self.allowed()}")
        return value

    def descriptor(self) -> ParameterDescriptor:
        """The ROS descriptor: description, range or choices, read-only unless live."""
        text = self.description + ("" if self.live else " (read-only: set at start-up)")
        descriptor = ParameterDescriptor(name=self.name, description=text, read_only=not self.live)
        if self.choices:
            descriptor.additional_constraints = self.allowed()
        if self.low is not None:
            if self.type is int:
                descriptor.integer_range = [IntegerRange(from_value=int(self.low), to_value=int(self.high), step=1)]
            else:
                descriptor.floating_point_range = [FloatingPointRange(from_value=float(self.low),
                                                                      to_value=float(self.high), step=0.0)]
        return descriptor


#: Every parameter of the node, in the order of ``femtrack_node.yaml``.
SPECS = (
    Spec("mode", "default", "Tracking mode: 'default' (fast local refinement, GA at t = 0 and on loss) or "
         "'paper' (the published GA every frame)", choices=MODES, tracker=True),
    Spec("model_path", "", "Shape model (.npz written by femtrack_core.datasets.build_ssm), or a surface mesh "
         "(.stl, .ply, .obj, mm) of a known shape with model_landmarks; empty: the embedded default", check=_model_file,
         expects="an existing shape model (.npz) or mesh (.stl, .ply, .obj) file, or '' for the embedded default"),
    Spec("model_landmarks", "", "For a mesh model_path: YAML of its landmarks, name: [x, y, z] mm in the mesh's "
         "coordinates", check=_landmarks_file, expects="an existing YAML file, or '' (an .npz model has its own)"),
    Spec("initialisation", "auto", "How a track starts: 'auto' (landmarks or an initial pose when they arrive; "
         "until then, and after 2 lost frames in a row, the femur is searched for in the images, a few seconds "
         "per search; default mode only: paper mode starts from landmarks or a pose alone, as the paper), "
         "'landmarks' (only landmarks or an initial pose, as the paper; frames wait for them) or "
         "'pose' (only an initial pose; landmarks are refused)", choices=INITIALISATION_RULES, tracker=True),
    Spec("seed", 0, "Seed of the GA's random generator (same seed, same input: same poses)", low=0, high=2 ** 31 - 1,
         tracker=True),
    Spec("sync_slop", 0.01, "Largest stamp difference of the two views' images in a pair; stamps going back by "
         "more than this start a new sequence", low=0.0, high=10.0, unit="s"),
    Spec("sync_queue_size", 50, "Unpaired images kept per view while waiting for the other view", low=1, high=1000),
    Spec("image_qos", "auto", "QoS of the image subscriptions: 'auto' (reliable, best effort while an image "
         "publisher offers only best effort), 'reliable' or 'sensor_data' (best effort)",
         choices=tuple(IMAGE_QOS_CHOICES)),
    Spec("calibration_type", "xray", "Calibration messages: 'xray' (femtrack/XRayCalibration) or 'camera_info' "
         "(sensor_msgs/CameraInfo, p in the world frame; see the README)", choices=("xray", "camera_info")),
    Spec("calibration_durability", "transient_local", "Durability of the calibration subscriptions: "
         "'transient_local' (latched calibrations) or 'volatile'", choices=("transient_local", "volatile")),
    Spec("camera_info_pixel_spacing", 0.0003, "Detector pitch for camera_info calibrations", low=1e-6, high=0.01,
         unit="m"),
    Spec("band_px", 25.0, "Edges are kept within this distance of the predicted silhouette", low=1.0, high=500.0,
         unit="px", live=True, tracker=True),
    Spec("edge_sigma_px", 2.0, "Canny smoothing", low=0.1, high=20.0, unit="px", live=True, tracker=True),
    Spec("edge_low_threshold", 0.02, "Canny low hysteresis threshold (image scaled to [0, 1])", low=0.0, high=1.0,
         live=True, tracker=True),
    Spec("edge_high_threshold", 0.05, "Canny high hysteresis threshold (image scaled to [0, 1]), "
         ">= edge_low_threshold", low=0.0, high=1.0, live=True, tracker=True),
    Spec("lost_residual_mm", 1.5, "A frame is lost if the median silhouette-to-contour distance stays above this "
         "after the global search", low=0.01, high=100.0, unit="mm", live=True, tracker=True),
    Spec("min_support", 0.5, "A frame is lost if less than this fraction of the model's outer outline has an "
         "image edge of the model's polarity within 4 px", low=0.0, high=1.0, live=True, tracker=True),
    Spec("min_determinacy_mm", 0.25, "Default mode: a frame is lost ('pose not determined by the views') if moving "
         "the pose 3 mm or turning it 3 deg along its weakest direction changes the outline's point-to-ray distances "
         "by less than this RMS (views a few degrees apart barely see depth); 0: no test", low=0.0, high=10.0,
         unit="mm", live=True, tracker=True),
    Spec("image_polarity", "auto", "How the images show bone: 'auto' (decided per view at initialisation), "
         "'bright' (bone bright, as DRRs) or 'dark' (bone dark, the usual fluoroscopy display)", choices=POLARITIES,
         tracker=True),
    Spec("field_of_view", "auto", "Where edges are taken: 'auto' (inside the detected image-intensifier disc or "
         "collimated rectangle), 'none' (the whole image) or 'MASK_A,MASK_B' (mask image files, non-zero = "
         "exposed)", check=_field_of_view,
         expects="'auto', 'none' or two existing mask image files 'MASK_A,MASK_B'"),
    Spec("side", "auto", "The knee: 'auto' (decided from the landmarks at initialisation), 'left' or 'right' "
         "(the shape model is mirrored for the other knee)", choices=SIDE_RULES, tracker=True),
    Spec("silhouette", "all", "Contour edges fitted in default mode: 'all' (bone) or 'outer' (only the outer "
         "outline: solid implants show no folds inside their shadow)", choices=SILHOUETTE_RULES, tracker=True),
    Spec("queue_policy", "latest", "Frames arriving while the tracker is busy: 'latest' (live: only the newest "
         "pair waits, each pair it replaces gets a LOST state 'skipped: tracker busy') or 'all' (replays, "
         "validation: every frame tracked in order)", choices=QUEUE_POLICIES),
    Spec("max_pending_frames", 100, "With queue_policy 'all': paired frames waiting for the tracker before new "
         "ones are refused (each refused frame still gets a LOST state)", low=1, high=100000, live=True),
    Spec("publish_overlays", False, "Publish overlay images (X-ray, contour green, silhouette red): for "
         "inspection; about 8 ms and 6 MB per 1024^2 frame", live=True),
    Spec("world_frame", "world", "frame_id of the poses and parent of model_frame on /tf: the frame of the "
         "calibrations' geometry",
         check=_frame_id, expects="a non-empty frame id"),
    Spec("model_frame", "femur", "tf frame of the tracked model (world_frame -> model_frame on /tf)",
         check=_frame_id, expects="a non-empty frame id"),
    Spec("anatomical_frame", "femur_anatomical", "tf frame of the femur's anatomical frame (model_frame -> "
         "anatomical_frame on /tf; only for a model with anatomy metadata)", check=_frame_id, expects="a non-empty frame id"),
    Spec("autostart", True, "Configure and activate at start-up (otherwise wait for lifecycle transitions)",
         in_config=False),
)

BY_NAME = {spec.name: spec for spec in SPECS}
_CONFIG_SPECS = tuple(spec for spec in SPECS if spec.in_config)


def _validate(config) -> None:
    for spec in _CONFIG_SPECS:
        object.__setattr__(config, spec.name, spec.coerce(getattr(config, spec.name)))
    if config.edge_high_threshold < config.edge_low_threshold:
        raise ParameterError(f"parameter 'edge_high_threshold': got {config.edge_high_threshold!r}, expected a "
                             f"number >= edge_low_threshold ({config.edge_low_threshold!r})")
    is_mesh = Path(config.model_path).suffix.lower() in MESH_SUFFIXES
    if is_mesh and not config.model_landmarks:
        raise ParameterError(f"parameter 'model_landmarks': got '', expected its landmarks YAML for the mesh "
                             f"model_path {config.model_path!r}")
    if config.model_landmarks and not is_mesh:
        raise ParameterError(f"parameter 'model_landmarks': got {config.model_landmarks!r}, expected '' "
                             f"(only a mesh model_path, .stl/.ply/.obj, takes landmarks)")


def _tracker_config(config) -> TrackerConfig:
    """The tracker settings among these parameters (the :class:`Spec` entries marked ``tracker``).

    ``field_of_view`` too: with mask files the tracker is given the masks
    (:class:`~femtrack_ros.processing.FrameProcessor`) and detects none.
    """
    values = {spec.name: getattr(config, spec.name) for spec in _CONFIG_SPECS if spec.tracker}
    field_of_view = config.field_of_view if config.field_of_view in FIELD_OF_VIEW_RULES else "none"
    return TrackerConfig(**values, field_of_view=field_of_view)


def _replace(config, **values):
    """A copy with some values replaced, validated again."""
    return dataclasses.replace(config, **values)


NodeConfig = make_dataclass(
    "NodeConfig", [(spec.name, spec.type, dataclasses.field(default=spec.default)) for spec in _CONFIG_SPECS],
    frozen=True,
    namespace={"__post_init__": _validate, "tracker_config": _tracker_config, "replace": _replace,
               "__module__": __name__,
               "__doc__": "The node's parameters, validated: one field per :data:`SPECS` entry (but autostart).\n\n"
                          "``NodeConfig()`` holds the defaults; construction raises ParameterError for a bad value."})


def default_config(**values) -> NodeConfig:
    """The node's default parameters, with some replaced (``default_config(mode="paper")``)."""
    unknown = sorted(set(values) - {spec.name for spec in _CONFIG_SPECS})
    if unknown:
        raise ParameterError(_unknown(unknown[0]))
    return NodeConfig(**values)


def _unknown(name: str) -> str:
    return f"parameter '{name}': not a parameter of {NODE_NAME}; expected one of {', '.join(BY_NAME)}"


def parse_value(text: str):
    """A ``-p NAME:=VALUE`` value as rcl reads it: a YAML scalar (``40`` int, ``40.0`` float, ``true`` bool)."""
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError:
        return text
    if value is None:
        return ""  # `model_path:=` is the empty string
    return value if isinstance(value, (bool, int, float, str)) else text


def params_file_values(path, namespace: str = DEFAULT_NAMESPACE) -> dict:
    """The parameters a ROS params file sets for the node ``namespace/femtrack_node``.

    Sections are matched to the node as rclpy and rclcpp match them: the
    section name (``/`` prepended if missing) against the node's fully
    qualified name, ``/*`` matching one name and ``/**`` any number of names
    (``/**`` every node, ``/**/femtrack_node`` the node in any namespace);
    later sections win.

    Raises
    ------
    ParameterError
        If the file cannot be read or is not a params file.
    """
    try:
        document = yaml.safe_load(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as error:
        raise ParameterError(f"params file {path}: {' '.join(str(error).split())}") from None
    if not isinstance(document, dict):
        raise ParameterError(f"params file {path}: expected 'NODE: {{ros__parameters: {{NAME: VALUE}}}}' sections")
    node = f"{namespace.rstrip('/')}/{NODE_NAME}"
    values = {}
    for section, content in document.items():
        if not isinstance(content, dict) or not isinstance(content.get("ros__parameters"), dict):
            raise ParameterError(f"params file {path}: section {section!r} has no 'ros__parameters' mapping")
        if re.fullmatch(_section_pattern(str(section)), node):
            values.update(content["ros__parameters"])
    return values


def _section_pattern(section: str) -> str:
    """The regular expression of a params-file section name (rclcpp's parameter_map: ``/*`` -> ``(/\\w+)``)."""
    section = section if section.startswith("/") else f"/{section}"
    return "".join(r"(/\w+)" if part == "/*" else re.escape(part) if part != "*" else "*"
                   for part in re.split(r"(/\*|\*)", section) if part)


def config_from_overrides(overrides=(), params_files=(), namespace: str = DEFAULT_NAMESPACE) -> NodeConfig:
    """The node's parameters from params files and then ``NAME:=VALUE`` overrides, as ``femtrack node`` takes them.

    Raises
    ------
    ParameterError
        Naming the parameter, the value and what is allowed.
    """
    values = {}
    for path in params_files:
        values.update(params_file_values(path, namespace))
    for override in overrides:
        name, separator, text = override.partition(":=")
        if not separator:
            raise ParameterError(f"expected NAME:=VALUE, got {override!r}")
        values[name] = parse_value(text)
    return config_from_values(values)


def config_from_values(values: dict) -> NodeConfig:
    """:class:`NodeConfig` from name -> value (``autostart`` and ``use_sim_time`` are taken and ignored)."""
    for name in values:
        if name not in BY_NAME and name != "use_sim_time":
            raise ParameterError(_unknown(name))
    return NodeConfig(**{name: value for name, value in values.items() if name in BY_NAME and BY_NAME[name].in_config})


def params_file_text() -> str:
    """``femtrack_node.yaml``: every parameter with its description and default."""
    lines = ["# femtrack_node parameters with their defaults "
             "(femtrack node --ros-args --params-file femtrack_ros/femtrack_node.yaml)",
             f"/**/{NODE_NAME}:", "  ros__parameters:"]
    for spec in SPECS:
        lines.append(f"    # {spec.description}; {spec.allowed()}{'' if spec.live else '; read-only'}")
        value = (str(spec.default).lower() if spec.type is bool else f'"{spec.default}"' if spec.type is str
                 else repr(spec.default))
        lines.append(f"    {spec.name}: {value}")
    return "\n".join(lines) + "\n"


def help_text() -> str:
    """The parameter list of ``femtrack node --help``."""
    return "\n".join(f"  {spec.name} (default {spec.default!r}{'' if spec.live else ', read-only'}): "
                     f"{spec.description}; {spec.allowed()}" for spec in SPECS)
