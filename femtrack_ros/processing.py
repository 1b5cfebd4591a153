"""One paired frame in, one set of output messages out: shared by the live node and ``femtrack track``.

:class:`FrameProcessor` owns the tracker and turns decoded input messages
into the node's output messages, without any rclpy executor, so the live node
and the offline bag tracker produce the same outputs for the same frames.

Every frame yields exactly one ``femtrack/TrackerState`` (status OK,
INITIALISING, LOST, BAD_INPUT or WAITING_FOR_LANDMARKS); a pose is published
only when the status is OK or INITIALISING, and with it the anatomical pose,
``/tf`` (world -> model, model -> anatomical frame) and the mesh marker.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from sensor_msgs.msg import Image
from std_msgs.msg import Header
from tf2_msgs.msg import TFMessage

from femtrack.msg import Landmarks, TrackerState, XRayCalibration
from femtrack_core.anatomy import has_anatomical_frame, model_anatomical_frame
from femtrack_core.image_files import read_mask
from femtrack_core.initialisation import InitialPose
from femtrack_core.ssm import ShapeModel, default_model, load_model
from femtrack_core.tracker import FemurTracker, FrameResult, TrackerConfig
from femtrack_core.transform import SimilarityTransform
from femtrack_ros.conversions import (MM_PER_M, ConversionError, array_to_image, calibration_to_view,
                                      camera_info_to_view, covariance_to_msg, image_to_array, landmark_fit_to_state,
                                      landmarks_to_arrays,
                                      mesh_points, mesh_to_marker, msg_to_pose, ns_to_stamp, overlay_image,
                                      pose_to_msg, silhouette_to_msg, stamp_to_ns, transform_to_msg)
from femtrack_ros.parameters import NodeConfig, field_of_view_masks
from femtrack_ros.sync import CalibrationBuffer, PairSynchroniser

VIEW_NAMES = ("view_a", "view_b")
#: Latencies kept for diagnostics (the last ones).
LATENCIES_KEPT = 1000


@dataclass(frozen=True)
class PairedFrame:
    """A paired frame ready for the tracker: what :meth:`InputAssembler.add_image` emits."""

    stamp_ns: int
    images: tuple
    views: tuple
    received: float
    sequence: int = 0  # stamps that jumped back start a new one (a replay started again)
    index: int = 0  # paired frames before this one (the state's frame_index)


class InputAssembler:
    """Pairs images by stamp and attaches the calibrations valid at the pair's stamp.

    The live node and ``femtrack track`` feed it the same messages in the
    same order, so they see the same frames.

    Parameters
    ----------
    slop_ns : int
        Largest stamp difference of a pair, ns.
    queue_size : int
        Unpaired images kept per view.
    camera_info_pixel_spacing_m : float, m
        Detector pitch used for ``sensor_msgs/CameraInfo`` calibrations.
    """

    def __init__(self, slop_ns: int, queue_size: int, camera_info_pixel_spacing_m: float = 0.0003):
        self.synchroniser = PairSynchroniser(slop_ns, queue_size)
        self._calibrations = (CalibrationBuffer(), CalibrationBuffer())
        self._pixel_spacing = camera_info_pixel_spacing_m
        self._paired = 0

    @classmethod
    def from_config(cls, config: NodeConfig) -> "InputAssembler":
        """The assembler the node's parameters describe (``sync_slop``, ``sync_queue_size``, ...)."""
        return cls(int(round(config.sync_slop * 1e9)), config.sync_queue_size, config.camera_info_pixel_spacing)

    def add_calibration(self, view: int, message) -> None:
        """Store a calibration (XRayCalibration or CameraInfo); raises ConversionError if unusable."""
        if isinstance(message, XRayCalibration):
            geometry = calibration_to_view(message)
        else:
            geometry = camera_info_to_view(message, self._pixel_spacing)
        self._calibrations[view].add(stamp_to_ns(message.header.stamp), geometry)

    def add_image(self, view: int, message: Image, received: float) -> list[PairedFrame]:
        """Add one view's image; returns the frames it completes."""
        frames = []
        for stamp, image_a, image_b, sequence in self.synchroniser.add(view, stamp_to_ns(message.header.stamp),
                                                                        message):
            frames.append(PairedFrame(stamp, (image_a, image_b), tuple(b.lookup(stamp) for b in self._calibrations),
                                      received, sequence, self._paired))
            self._paired += 1
        return frames

    def clear(self) -> None:
        """Forget waiting images (calibrations stay: a static rig publishes them once)."""
        self.synchroniser.clear()


@dataclass
class FrameOutputs:
    """The messages one frame produces (``None``: not published for this frame)."""

    state: TrackerState
    pose: PoseStamped | None = None
    pose_with_covariance: PoseWithCovarianceStamped | None = None
    pose_anatomical: PoseStamped | None = None
    transforms: TFMessage | None = None
    silhouettes: tuple = ()
    overlays: tuple = ()
    mesh: object | None = None


@dataclass
class ProcessorCounters:
    """Frames seen by the processor, by outcome."""

    frames: int = 0
    ok: int = 0
    initialising: int = 0
    lost: int = 0
    bad_input: int = 0
    waiting: int = 0
    sequences: int = 0  # new sequences started (stamps jumped back: a replay started again)
    last_lost_reason: str = ""
    #: Per view, how the last tracked frame's image was read (polarity, field of view, window).
    image_notes: tuple = ()
    #: Latencies (s) of the last processed frames, bounded (a node runs for hours).
    latencies: deque = field(default_factory=lambda: deque(maxlen=LATENCIES_KEPT))


class FrameProcessor:
    """Tracks paired frames and builds the output messages.

    Parameters
    ----------
    model : ShapeModel
    config : TrackerConfig
    world_frame : str
        ``frame_id`` of the poses and the mesh.
    publish_overlays : bool
        Build the overlay images (costs a copy of each image per frame).
    model_frame, anatomical_frame : str
        tf frames of the model and of the femur's anatomical frame.
    masks : ((H, W) bool or None, (H, W) bool or None)
        Fields of view given by the user (``field_of_view: MASK_A,MASK_B``);
        ``None``: the tracker's ``field_of_view`` rule.

    Poses on the outputs are of the model's source coordinates
    (:attr:`~femtrack_core.ssm.ShapeModel.source_frame`: the SSM's model
    frame, or a mesh file's own coordinates), as are initial poses in.
    """

    def __init__(self, model: ShapeModel, config: TrackerConfig, *, world_frame: str = "world",
                 publish_overlays: bool = False, model_frame: str = "femur",
                 anatomical_frame: str = "femur_anatomical", masks=(None, None)):
        self._model = model
        self._tracker = FemurTracker(model, config)
        self._masks = tuple(masks)
        if len(self._masks) != 2:
            raise ValueError(f"masks: expected one per view (2), got {len(self._masks)}")
        self._world_frame = world_frame
        self._publish_overlays = publish_overlays
        self._model_frame = model_frame
        self._anatomical_frame = anatomical_frame
        #: Whether the model has the anatomy metadata of the femur's anatomical frame (an implant mesh has not).
        self.has_anatomy = has_anatomical_frame(model)
        # The shape (SSM weights) and scale of the last mesh, and the shape's anatomical frame in the model frame.
        self._shape_key: tuple | None = None
        self._anatomy: SimilarityTransform | None = None
        self._sequence = 0
        # The latest landmarks or initial pose, and the stamp of the last one used.
        self._initialisation: Landmarks | PoseWithCovarianceStamped | None = None
        self._initialisation_used_ns: int | None = None
        self.counters = ProcessorCounters()
        #: The tracker's result of the last processed frame (None if it was not tracked).
        self.last_result: FrameResult | None = None
        #: The last landmark initialisation (triangulated landmarks, ray gaps, residuals), if any.
        self.last_initialisation: InitialPose | None = None

    @classmethod
    def from_config(cls, config: NodeConfig, model: ShapeModel | None = None) -> "FrameProcessor":
        """The processor the node's parameters describe.

        Parameters
        ----------
        config : NodeConfig
        model : ShapeModel, optional
            The shape model to track; default: the one ``config.model_path``
            names (the embedded default model if empty).
        """
        if model is None:
            model = load_model(config.model_path, config.model_landmarks) if config.model_path else default_model()
        masks = tuple(read_mask(path) for path in field_of_view_masks(config.field_of_view)) or (None, None)
        return cls(model, config.tracker_config(), world_frame=config.world_frame,
                   publish_overlays=config.publish_overlays, model_frame=config.model_frame,
                   anatomical_frame=config.anatomical_frame, masks=masks)

    @property
    def tracker(self) -> FemurTracker:
        return self._tracker

    def set_landmarks(self, message: Landmarks) -> None:
        """Store landmark clicks; a newer set re-initialises at the next frame at or after its stamp."""
        self._initialisation = message

    def set_initial_pose(self, message: PoseWithCovarianceStamped) -> None:
        """Store a known pose (e.g. the last good pose before a restart); it re-initialises like landmarks.

        The message carries no scale: the model starts at scale 1 (the
        frame-0 fit then adjusts an SSM's scale as after landmarks).
        """
        self._initialisation = message

    def reset(self) -> None:
        """Forget the pose, the fitted shape and the stored clicks: re-initialise from new landmarks or a pose."""
        self._tracker.reset()
        self._initialisation = None

    def apply(self, config: NodeConfig) -> None:
        """Use the run-time parameters of ``config`` (thresholds, band, overlays) from the next frame on.

        The track (pose, shape) is kept; parameters that are read-only at run
        time must not differ (the tracker refuses another mode).
        """
        self._tracker.reconfigure(config.tracker_config())
        self._publish_overlays = config.publish_overlays

    def _start_sequence(self, sequence: int) -> None:
        """A replay started again: track it from its own initialisation, as the first time."""
        self._sequence = sequence
        self._tracker.reset()
        self._initialisation_used_ns = None  # the stored landmarks or pose apply again at their stamp
        self.counters.sequences += 1

    def process(self, frame: PairedFrame) -> FrameOutputs:
        """Track one paired frame (calibrations ``None`` where none was received)."""
        stamp_ns, images, views, received = frame.stamp_ns, frame.images, frame.views, frame.received
        if frame.sequence != self._sequence:
            self._start_sequence(frame.sequence)
        index = frame.index
        self.counters.frames += 1
        self.last_result = None
        header = Header(stamp=ns_to_stamp(stamp_ns), frame_id=self._world_frame)
        try:
            arrays = self._check_inputs(images, views)
            initialising = self._maybe_initialise(stamp_ns, views, arrays)
            config = self._tracker.config
            if self._tracker.pose is None and not config.searches_images:
                self.counters.waiting += 1
                text = ("waiting for an initial pose on the initial_pose topic" if config.initialisation == "pose"
                        else "waiting for landmarks on the landmarks topic (or an initial pose)")
                if config.initialisation == "auto":
                    text += " (paper mode does not search the images: initialisation auto is landmarks there)"
                return FrameOutputs(self._state(header, index, TrackerState.STATUS_WAITING_FOR_LANDMARKS, text,
                                                received))
            result = self.last_result = self._tracker.track_images(views, arrays, self._masks)
        except (ConversionError, ValueError) as error:
            self.counters.bad_input += 1
            return FrameOutputs(self._state(header, index, TrackerState.STATUS_BAD_INPUT, str(error), received))
        self.counters.image_notes = result.image_notes
        if result.lost:
            status, text = TrackerState.STATUS_LOST, f"track lost: {result.lost_reason}"
            if result.initialisation:
                # Found in the images but not trusted (e.g. a fitted shape nothing verified): say it was found.
                text += f" (the femur was found in the images: {result.initialisation})"
            self.counters.lost += 1
            self.counters.last_lost_reason = result.lost_reason
        elif initialising or result.initialisation:
            views_text = "; ".join(f"{name}: {note}" for name, note in zip(VIEW_NAMES, result.image_notes))
            if result.initialisation:
                source = f"the images ({result.initialisation})"
            else:
                source = "a pose" if isinstance(self._initialisation, PoseWithCovarianceStamped) else "landmarks"
                clicked_ns = stamp_to_ns(self._initialisation.header.stamp)
                if clicked_ns != stamp_ns:
                    # Applied to the first frame at or after their stamp: the bone may have moved since.
                    source += (f" of stamp {clicked_ns / 1e9:.3f} s, applied to this frame "
                               f"({(stamp_ns - clicked_ns) / 1e6:.0f} ms later)")
                if self.last_initialisation is not None and source.startswith("landmarks"):
                    fit = self.last_initialisation
                    source += f" ({np.count_nonzero(np.isfinite(fit.residuals))} landmarks, RMS {fit.rms:.1f} mm)"
                    source += f"; side {fit.side_note}"
                    if np.isfinite(result.clicked_turn_deg):
                        # What the silhouettes cannot check (with a fitted shape, frame 0 is LOST beyond
                        # ok_max_error_deg less CLICKED_TURN_MARGIN_DEG, ok_max_error_mm less CLICKED_ORIGIN_MARGIN_MM).
                        source += (f"; the clicked epicondyles turn the fit {result.clicked_turn_deg:+.1f} deg about "
                                   f"the long axis and put its origin "
                                   f"{np.abs(result.clicked_origin_mm).max():.1f} mm off along an anatomical axis")
            status, text = TrackerState.STATUS_INITIALISING, f"initialised from {source}; {views_text}"
            self.counters.initialising += 1
        else:
            status, text = TrackerState.STATUS_OK, ""
            self.counters.ok += 1
        outputs = FrameOutputs(self._state(header, index, status, text, received, result))
        if status == TrackerState.STATUS_INITIALISING and initialising:
            outputs.state.initialisation_stamp = self._initialisation.header.stamp
            if isinstance(self._initialisation, Landmarks) and self.last_initialisation is not None:
                fit = self.last_initialisation
                landmark_fit_to_state(outputs.state, fit.names, fit.ray_gaps, fit.residuals, fit.rms)
        elif status == TrackerState.STATUS_INITIALISING:
            outputs.state.initialisation_stamp = header.stamp
        if status != TrackerState.STATUS_LOST:
            outputs.pose = PoseStamped(header=header, pose=outputs.state.pose)
            if outputs.state.covariance[0] >= 0.0:
                outputs.pose_with_covariance = PoseWithCovarianceStamped(header=header)
                outputs.pose_with_covariance.pose.pose = outputs.state.pose
                outputs.pose_with_covariance.pose.covariance = outputs.state.covariance
            self._bone_outputs(outputs, header, result.pose)
        outputs.silhouettes, outputs.overlays = self._displays(header, result, arrays)
        self.counters.latencies.append(outputs.state.latency)
        return outputs

    # ------------------------------------------------------------- internals
    def _check_inputs(self, images, views) -> tuple:
        arrays = []
        for name, image, view in zip(VIEW_NAMES, images, views):
            if view is None:
                raise ConversionError(f"{name}/calibration: no calibration received for this view")
            try:
                array = image_to_array(image)
            except ConversionError as error:
                raise ConversionError(f"{name}/image: {error}") from None
            expected = (view.image_size[1], view.image_size[0])
            if array.shape != expected:
                raise ConversionError(f"{name}/image: size {array.shape[1]} x {array.shape[0]} does not match "
                                      f"its calibration's {expected[1]} x {expected[0]} (width x height)")
            arrays.append(array)
        return tuple(arrays)

    def _maybe_initialise(self, stamp_ns: int, views, arrays) -> bool:
        """Initialise from the stored landmarks or pose if they are new and due; True if it did."""
        message = self._initialisation
        if message is None:
            return False
        stamp = stamp_to_ns(message.header.stamp)
        if stamp > stamp_ns or (self._initialisation_used_ns is not None and stamp <= self._initialisation_used_ns):
            return False
        # Mark the input as used before it is checked or the tracker can fail
        # on it, so that a bad one is reported once and not on every frame.
        self._initialisation_used_ns = stamp
        if isinstance(message, Landmarks) and self._tracker.config.initialisation == "pose":
            raise ConversionError("landmarks: not used: parameter initialisation is 'pose' (expected 'auto' or "
                                  "'landmarks' to start from clicks)")
        if isinstance(message, PoseWithCovarianceStamped):
            # The pose is of the model's source coordinates (as published): to the model frame.
            self._tracker.initialise_from_pose(msg_to_pose(message.pose.pose) * self._tracker.model.source_frame)
            return True
        landmarks = message
        pixels_a, pixels_b = landmarks_to_arrays(landmarks, self._model.landmark_names)
        for name, pixels, view in zip(VIEW_NAMES, (pixels_a, pixels_b), views):
            clicked = ~np.isnan(pixels[:, 0])  # NaN: not clicked in this view
            inside = ~clicked
            inside[clicked] = view.contains(pixels[clicked])
            if not np.all(inside):
                outside = [self._model.landmark_names[i] for i in np.flatnonzero(~inside)]
                raise ConversionError(f"landmarks: {outside} lie outside the {name} image "
                                      f"({view.image_size[0]} x {view.image_size[1]})")
        self.last_initialisation = self._tracker.initialise(views, pixels_a, pixels_b)
        return True

    def not_tracked(self, frame: PairedFrame, reason: str) -> FrameOutputs:
        """The state of a frame the tracker does not see (skipped, queue full): LOST with the reason.

        It changes nothing in the processor (the track's last pose stays the
        warm start; the caller counts such frames), so the node may call it
        from its image callbacks while the worker tracks.
        """
        header = Header(stamp=ns_to_stamp(frame.stamp_ns), frame_id=self._world_frame)
        return FrameOutputs(self._state(header, frame.index, TrackerState.STATUS_LOST, reason, frame.received))

    def _state(self, header, index, status, text, received, result=None) -> TrackerState:
        state = TrackerState(header=header, status=status, message=text, frame_index=index)
        state.covariance[0] = -1.0  # covariance not estimated (sensor_msgs convention)
        if result is not None:
            state.pose = pose_to_msg(result.pose * self._tracker.model.source_frame.inverse())
            if np.any(result.covariance):
                state.covariance = covariance_to_msg(result.covariance)
            state.scale = float(result.pose.scale)
            state.shape_weights = result.shape_weights.astype(float).tolist()
            state.cost = float(result.mean_distance / MM_PER_M) if np.isfinite(result.mean_distance) else -1.0
            state.generations = int(result.generations)
            state.cost_evaluations = int(result.evaluations)
        state.latency = float(time.monotonic() - received)
        return state

    def _bone_outputs(self, outputs: FrameOutputs, header: Header, pose: SimilarityTransform) -> None:
        """The anatomical pose, ``/tf`` and the mesh marker of a frame's pose (model -> world, mm).

        The tf model frame is the published pose's: the model's source
        coordinates (a mesh file's own), as ``/femtrack/pose``.
        """
        model = self._tracker.model  # the mirrored model for a right knee
        source = model.source_frame
        published = pose * source.inverse()
        key = (self._tracker.shape_weights.tobytes(), float(pose.scale), model.side)
        if key != self._shape_key:
            # A new shape (frame 0), scale (paper mode) or side: the anatomical frame, and the mesh,
            # which costs about 13 ms to serialise: it is sent only then, in the model frame.
            self._shape_key = key
            weights = self._tracker.shape_weights
            self._anatomy = source * model_anatomical_frame(model, weights) if self.has_anatomy else None
            points = mesh_points(source.apply(self._tracker.vertices), model.faces)
            outputs.mesh = mesh_to_marker(points, pose.scale, Header(stamp=header.stamp, frame_id=self._model_frame))
        transforms = [transform_to_msg(published, header, self._model_frame)]
        if self._anatomy is not None:
            outputs.pose_anatomical = PoseStamped(header=header, pose=pose_to_msg(published * self._anatomy))
            # The tf model frame is rigid (tf has no scale): the scale moves the anatomical origin.
            in_model_frame = SimilarityTransform(self._anatomy.rotation, pose.scale * self._anatomy.translation)
            transforms.append(transform_to_msg(in_model_frame, Header(stamp=header.stamp, frame_id=self._model_frame),
                                               self._anatomical_frame))
        outputs.transforms = TFMessage(transforms=transforms)

    def _displays(self, header, result, arrays) -> tuple[tuple, tuple]:
        silhouettes, overlays = [], []
        for name, match, contour, array in zip(VIEW_NAMES, result.correspondences, result.contours, arrays):
            view_header = Header(stamp=header.stamp, frame_id=name)
            silhouette = match.silhouette_pixels
            silhouettes.append(silhouette_to_msg(name, silhouette, contour, view_header))
            if self._publish_overlays:
                overlays.append(array_to_image(overlay_image(array, silhouette, contour), "rgb8", view_header))
        return tuple(silhouettes), tuple(overlays)
