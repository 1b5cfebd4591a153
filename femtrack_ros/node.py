"""``femtrack_node``: the lifecycle node that tracks the femur live.

Lifecycle: *configure* loads the SSM and creates the publishers,
subscriptions, reset service and diagnostics; *activate* starts tracking
(images received while inactive are ignored; landmarks and an initial pose
are kept for their stamp); *deactivate* stops it and
clears waiting frames; *cleanup* destroys everything configure made. With
``autostart`` (default) the node configures and activates itself. A
``change_state`` request for a transition the current state does not have
(by id or by label) answers ``success=False`` and logs why: rclpy 7.1.6 would
die on it by id (rclpy issue #1209), so the node checks it first.

Parameters (:mod:`femtrack_ros.parameters`): every value is checked when the
node starts; a bad one is one ``[ERROR]`` line naming the parameter, the
value and what is allowed, and ``main`` exits 1. At run time the thresholds,
the band, ``max_pending_frames`` and ``publish_overlays`` can change (applied
from the next frame); the others are read-only.

Names are relative to the node's namespace (``/femtrack`` by default, so the
topics are ``/femtrack/...``; ``-r __ns:=/knee1`` moves them all). Image
callbacks only pair messages (:class:`~femtrack_ros.sync.PairSynchroniser`) and
hand the pair to a worker thread that tracks, so a slow frame (the GA at
t = 0 or on recovery) never makes DDS drop images. ``queue_policy``: with
``latest`` (live) only the newest pair waits for the worker, a pair it replaces
is answered at once, LOST "skipped: tracker busy", and the worker then takes the
newest; with ``all`` (replays) every pair is tracked in order, and a pair that
cannot be queued (``max_pending_frames``) is answered LOST with the reason.
Every paired frame yields one ``state`` (``header.stamp`` the pair's stamp,
``frame_index`` its place in pairing order). Images DDS lost before the callback
saw them are counted per view from the publication sequence numbers
(:class:`~femtrack_ros.sync.PublicationGaps`) and reported in ``/diagnostics``.

Run: ``femtrack node [--ros-args -p mode:=paper ...]``, ``python -m femtrack_ros.node``
or, on a full ROS install, ``ros2 run femtrack femtrack_node``.
"""

from __future__ import annotations

import gc
import queue
import sys
import threading
import time

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from rcl_interfaces.msg import SetParametersResult
from rclpy.executors import ExternalShutdownException
from rclpy.lifecycle import Node as LifecycleNode
from rclpy.lifecycle import State, TransitionCallbackReturn
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, Image
from std_srvs.srv import Trigger
from tf2_msgs.msg import TFMessage
from visualization_msgs.msg import Marker

from femtrack.msg import Landmarks, Silhouette, TrackerState, XRayCalibration
from femtrack_ros import topics
from femtrack_ros.conversions import ConversionError
from femtrack_ros.parameters import BY_NAME, SPECS, NodeConfig, ParameterError, config_from_values, help_text
from femtrack_ros.processing import FrameOutputs, FrameProcessor, InputAssembler, PairedFrame
from femtrack_ros.shutdown import is_shutdown_race
from femtrack_ros.sync import PublicationGaps

NODE_NAME = topics.NODE_NAME
IMAGE_QOS_CHECK_PERIOD_S = 0.5  # how soon `image_qos: auto` follows a new image publisher's QoS
#: The state message of a frame ``queue_policy: latest`` did not track (followed by what the tracker is busy with).
SKIPPED = "skipped: tracker busy"


class FemtrackNode(LifecycleNode):
    """Tracks the femur from two calibrated views and landmark clicks (see the module docstring).

    Raises
    ------
    ParameterError
        If a start-up parameter is unknown or refused (the node is destroyed first).
    """

    def __init__(self, *, namespace: str = topics.DEFAULT_NAMESPACE, **kwargs):
        super().__init__(NODE_NAME, namespace=namespace, **kwargs)
        # rclpy 7.1.6 raises inside the service callback (and so kills the process) on a
        # transition id the current state does not have (rclpy #1209): check requests first.
        self._rclpy_change_state = self._service_change_state.callback
        self._service_change_state.callback = self._on_change_state
        try:
            self._settings = self._declare_parameters()
        except ParameterError as error:
            self.get_logger().error(str(error))  # the one line a user sees
            self.destroy_node()
            raise
        self.add_pre_set_parameters_callback(self._integers_as_doubles)
        self.add_on_set_parameters_callback(self._check_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self._processor: FrameProcessor | None = None
        self._inputs: InputAssembler | None = None
        self._lock = threading.Lock()
        self._work: queue.Queue = queue.Queue()
        # queue_policy latest: the newest pair waiting for the worker (a "latest" item in _work announces it).
        self._pending: PairedFrame | None = None
        self._worker: threading.Thread | None = None
        self._active = False
        self._image_subscriptions: list = []
        self._input_subscriptions: list = []
        self._reset_service = None
        self._timers: list = []
        self._outputs = {}
        self._input_errors = 0
        self._frames_out = 0
        self._skipped = 0
        # The frame the worker is tracking and since when (monotonic s), for the skipped frames' states.
        self._busy_with: tuple[int, float] | None = None
        self._refused = 0
        self._dds_lost = (PublicationGaps(), PublicationGaps())
        self._last_error = ""

    # ------------------------------------------------------------ parameters
    def _declare_parameters(self) -> NodeConfig:
        """Check the start-up values, declare every parameter with its descriptor; the validated values."""
        # rclpy refuses an integer for a double and has no words for the rest: the
        # overrides (-p, params files) go through the shared validation first.
        overrides = self._parameter_overrides
        for name, override in list(overrides.items()):
            spec = BY_NAME.get(name)
            if spec is None:
                if not self.has_parameter(name):  # use_sim_time etc. are rclpy's own
                    raise ParameterError(f"parameter '{name}': not a parameter of {NODE_NAME}; expected one of "
                                         f"{', '.join(BY_NAME)}")
                continue
            overrides[name] = Parameter(name, value=spec.coerce(override.value))
        for spec in SPECS:
            self.declare_parameter(spec.name, spec.default, spec.descriptor())
        return config_from_values({spec.name: self.get_parameter(spec.name).value for spec in SPECS})

    @staticmethod
    def _integers_as_doubles(parameters: list[Parameter]) -> list[Parameter]:
        return [Parameter(p.name, value=float(p.value))
                if p.name in BY_NAME and BY_NAME[p.name].type is float and p.type_ == Parameter.Type.INTEGER else p
                for p in parameters]

    def _changed_settings(self, parameters: list[Parameter]) -> NodeConfig:
        return self._settings.replace(**{p.name: p.value for p in parameters
                                         if p.name in BY_NAME and BY_NAME[p.name].in_config})

    def _check_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        # rclpy has refused read-only parameters, wrong types and values out of range.
        try:
            self._changed_settings(parameters)
        except ParameterError as error:
            return SetParametersResult(successful=False, reason=str(error))
        return SetParametersResult(successful=True)

    def _apply_parameters(self, parameters: list[Parameter]) -> None:
        self._settings = self._changed_settings(parameters)
        if self._processor is not None:
            self._work.put(("apply", self._settings))  # between frames, in the worker
        self.get_logger().info("set " + ", ".join(f"{p.name} = {p.value!r}" for p in parameters)
                               + ": applied from the next frame")

    # ------------------------------------------------------------- lifecycle
    def _on_change_state(self, request, response):
        wanted = request.transition
        available = [(t[0], t[1]) for t in self._state_machine.available_transitions]
        if not any(label == wanted.label if wanted.label else number == wanted.id for number, label in available):
            state = self._state_machine.current_state[1]
            names = ", ".join(f"{label} ({number})" for number, label in available)
            self.get_logger().warning(f"change_state: refused transition {wanted.label or wanted.id}: not available "
                                      f"in state '{state}' (available: {names})")
            response.success = False
            return response
        return self._rclpy_change_state(request, response)

    def on_configure(self, state: State) -> TransitionCallbackReturn:
        config = self._settings
        try:
            self._processor = FrameProcessor.from_config(config)
        except (ValueError, OSError) as error:
            self.get_logger().error(f"configure failed: model_path {config.model_path!r}: {error}")
            return TransitionCallbackReturn.FAILURE
        self._inputs = InputAssembler.from_config(config)
        model = self._processor.tracker.model
        self._create_entities(config)
        self._worker = threading.Thread(target=self._work_loop, name="femtrack-tracker", daemon=True)
        self._worker.start()
        # The interpreter holds ~10^6 long-lived objects (numpy, scipy, numba, the model): without this the cyclic
        # garbage collector's full passes over them took most of the image callbacks' time at 30 Hz.
        gc.freeze()
        self.get_logger().info(f"configured: {config.mode} mode, model with {model.n_vertices} vertices and "
                               f"{model.n_modes} modes; topics in {self.get_namespace()}")
        if not self._processor.has_anatomy:
            self.get_logger().info("the model has no anatomy metadata: no pose_anatomical and no "
                                   f"{config.model_frame} -> {config.anatomical_frame} transform")
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: State) -> TransitionCallbackReturn:
        self._active = True
        self.get_logger().info("active: tracking")
        return super().on_activate(state)

    def on_deactivate(self, state: State) -> TransitionCallbackReturn:
        self._active = False
        with self._lock:
            self._inputs.clear()
        self.get_logger().info("inactive: incoming images are ignored")
        return super().on_deactivate(state)

    def on_cleanup(self, state: State) -> TransitionCallbackReturn:
        self._teardown()
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: State) -> TransitionCallbackReturn:
        self._teardown()
        return TransitionCallbackReturn.SUCCESS

    # ------------------------------------------------------------ setting up
    def _create_entities(self, config: NodeConfig) -> None:
        output = topics.OUTPUT_QOS
        self._outputs = {
            "pose": self.create_lifecycle_publisher(PoseStamped, topics.POSE, output),
            "pose_with_covariance": self.create_lifecycle_publisher(PoseWithCovarianceStamped,
                                                                    topics.POSE_WITH_COVARIANCE, output),
            "state": self.create_lifecycle_publisher(TrackerState, topics.STATE, output),
            "silhouettes": (self.create_lifecycle_publisher(Silhouette, topics.SILHOUETTE_A, output),
                            self.create_lifecycle_publisher(Silhouette, topics.SILHOUETTE_B, output)),
            "overlays": (self.create_lifecycle_publisher(Image, topics.OVERLAY_A, output),
                         self.create_lifecycle_publisher(Image, topics.OVERLAY_B, output)),
            "mesh": self.create_lifecycle_publisher(Marker, topics.MESH, topics.MESH_QOS),
            "tf": self.create_lifecycle_publisher(TFMessage, topics.TF, topics.TF_QOS),
            "diagnostics": self.create_lifecycle_publisher(DiagnosticArray, topics.DIAGNOSTICS, 10),
        }
        if self._processor.has_anatomy:
            self._outputs["pose_anatomical"] = self.create_lifecycle_publisher(PoseStamped, topics.POSE_ANATOMICAL,
                                                                               output)
        calibration_qos = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE,
                                     durability=DurabilityPolicy.TRANSIENT_LOCAL
                                     if config.calibration_durability == "transient_local"
                                     else DurabilityPolicy.VOLATILE)
        calibration_type = XRayCalibration if config.calibration_type == "xray" else CameraInfo
        self._image_subscriptions = [self._subscribe_image(view, topics.IMAGE_QOS_CHOICES[config.image_qos])
                                     for view in (0, 1)]
        self._input_subscriptions = [
            self.create_subscription(calibration_type, topics.CALIBRATION_A,
                                     lambda m: self._on_calibration(0, m), calibration_qos),
            self.create_subscription(calibration_type, topics.CALIBRATION_B,
                                     lambda m: self._on_calibration(1, m), calibration_qos),
            self.create_subscription(Landmarks, topics.LANDMARKS, self._on_landmarks, topics.RELIABLE_INPUT_QOS),
            self.create_subscription(PoseWithCovarianceStamped, topics.INITIAL_POSE, self._on_initial_pose,
                                     topics.RELIABLE_INPUT_QOS),
        ]
        self._reset_service = self.create_service(Trigger, topics.RESET_SERVICE, self._on_reset)
        self._timers = [self.create_timer(1.0, self._publish_diagnostics)]
        if config.image_qos == "auto":
            self._timers.append(self.create_timer(IMAGE_QOS_CHECK_PERIOD_S, self._follow_image_publishers))

    def _subscribe_image(self, view: int, qos: QoSProfile):
        # A two-argument callback: rclpy passes the message info (publication sequence number) too.
        self._dds_lost[view].restart()
        return self.create_subscription(Image, (topics.IMAGE_A, topics.IMAGE_B)[view],
                                        lambda message, info: self._on_image(view, message, info), qos)

    def _follow_image_publishers(self) -> None:
        """``image_qos: auto``: reliable unless an image publisher offers only best effort (which a reliable
        subscription would never receive); reliable again once all offer it."""
        for view, subscription in enumerate(self._image_subscriptions):
            topic = subscription.topic_name
            publishers = self.get_publishers_info_by_topic(topic)
            reliable = all(p.qos_profile.reliability == ReliabilityPolicy.RELIABLE for p in publishers)
            if reliable == (subscription.qos_profile.reliability == ReliabilityPolicy.RELIABLE):
                continue
            qos = topics.RELIABLE_IMAGE_QOS if reliable else topics.IMAGE_QOS_CHOICES["sensor_data"]
            self.destroy_subscription(subscription)
            self._image_subscriptions[view] = self._subscribe_image(view, qos)
            self.get_logger().warning(
                f"{topic}: subscribing reliable again (every publisher offers it)" if reliable else
                f"{topic}: a publisher offers only best effort: subscribing best effort (large images can be "
                "lost on the way; publish them reliable to lose none)")

    def _teardown(self) -> None:
        self._active = False
        if self._worker is not None:
            self._work.put(None)
            self._worker.join(timeout=30.0)
            self._worker = None
        for subscription in self._image_subscriptions + self._input_subscriptions:
            self.destroy_subscription(subscription)
        self._image_subscriptions, self._input_subscriptions = [], []
        with self._lock:
            self._pending = None
        if self._reset_service is not None:
            self.destroy_service(self._reset_service)
            self._reset_service = None
        for timer in self._timers:
            self.destroy_timer(timer)
        self._timers = []
        for publisher in self._flat_publishers():
            self.destroy_publisher(publisher)
        self._outputs = {}
        self._processor = None

    def _flat_publishers(self):
        for value in self._outputs.values():
            yield from (value if isinstance(value, tuple) else (value,))

    # ------------------------------------------------------------- callbacks
    def _on_image(self, view: int, message: Image, info: dict) -> None:
        received = time.monotonic()
        skipped = []
        with self._lock:
            self._dds_lost[view].add(info["publication_sequence_number"])
            if not self._active:
                return
            for frame in self._inputs.add_image(view, message, received):
                if self._settings.queue_policy == "latest":
                    replaced, self._pending = self._pending, frame
                    if replaced is None:
                        self._work.put(("latest",))
                    else:
                        skipped.append(replaced)
                        self._skipped += 1
                elif self._work.qsize() >= self._settings.max_pending_frames:
                    # A full queue still yields the frame's state, in order, from the
                    # worker; a refused frame waits without its images (bounded memory).
                    self._refused += 1
                    self._work.put(("refused", PairedFrame(frame.stamp_ns, (), (), frame.received, frame.sequence,
                                                           frame.index)))
                else:
                    self._work.put(("frame", frame))
            busy = self._busy_with
        # Answered now, while the worker tracks another (a search for the femur takes seconds: say so).
        reason = SKIPPED if busy is None else f"{SKIPPED} (with frame {busy[0]} for {received - busy[1]:.1f} s)"
        for frame in skipped:
            self._publish(self._processor.not_tracked(frame, reason))

    def _on_calibration(self, view: int, message) -> None:
        try:
            with self._lock:
                self._inputs.add_calibration(view, message)
        except ConversionError as error:
            self._report_input_error(f"{(topics.CALIBRATION_A, topics.CALIBRATION_B)[view]}: {error}")

    def _on_landmarks(self, message: Landmarks) -> None:
        self._take_start(("landmarks", message), "landmarks")

    def _on_initial_pose(self, message: PoseWithCovarianceStamped) -> None:
        self._take_start(("initial_pose", message), "an initial pose")

    def _take_start(self, item, what: str) -> None:
        """Landmarks or an initial pose to the worker, also while inactive: they apply at their stamp.

        A script that publishes its clicks as the node comes up can send them
        between configure and activate (the subscriptions exist from configure
        on); dropped, they were lost without a word and the track started
        without them.
        """
        if not self._active:
            self.get_logger().info(f"{what} received while inactive: kept, used from the first frame at or after "
                                   "their stamp once active")
        self._work.put(item)

    def _on_reset(self, request, response):
        self._work.put(("reset",))
        response.success = True
        response.message = "re-initialising from the next landmarks or initial pose"
        return response

    def _report_input_error(self, text: str) -> None:
        self._input_errors += 1
        self._last_error = text
        self.get_logger().warning(text)

    # ------------------------------------------------------------ the worker
    def _work_loop(self) -> None:
        while True:
            item = self._work.get()
            if item is None:
                return
            try:
                self._handle(item)
            except Exception as error:  # noqa: BLE001 - one bad frame must not stop the tracker
                self._report_input_error(f"unexpected error while tracking: {error!r}")

    def _handle(self, item) -> None:
        kind = item[0]
        processor = self._processor
        if kind == "landmarks":
            processor.set_landmarks(item[1])
        elif kind == "initial_pose":
            processor.set_initial_pose(item[1])
        elif kind == "reset":
            processor.reset()
            self.get_logger().info("reset: waiting for landmarks or an initial pose")
        elif kind == "apply":
            processor.apply(item[1])
        elif kind == "refused":
            self._publish(processor.not_tracked(
                item[1], f"frame not processed: {self._settings.max_pending_frames} frames already waiting"))
        else:
            if kind == "latest":
                with self._lock:
                    frame, self._pending = self._pending, None
                if frame is None:  # cleared by a cleanup
                    return
            else:
                frame = item[1]
            sequences = processor.counters.sequences
            with self._lock:
                self._busy_with = (frame.index, time.monotonic())
            try:
                outputs = processor.process(frame)
            finally:
                with self._lock:
                    self._busy_with = None
            if processor.counters.sequences != sequences:
                self.get_logger().info(f"new sequence ({sequences + 1} so far): image stamps went back by more than "
                                       "sync_slop (a replay started again); tracking it from its landmarks or "
                                       "initial pose")
            if outputs.state.status == TrackerState.STATUS_BAD_INPUT:
                self._report_input_error(outputs.state.message)
            self._publish(outputs)

    def _publish(self, outputs: FrameOutputs) -> None:
        for name in ("pose", "pose_with_covariance", "pose_anatomical", "mesh"):
            message = getattr(outputs, name)
            if message is not None and name in self._outputs:
                self._outputs[name].publish(message)
        if outputs.transforms is not None:
            self._outputs["tf"].publish(outputs.transforms)
        for publisher, message in zip(self._outputs["silhouettes"], outputs.silhouettes):
            publisher.publish(message)
        for publisher, message in zip(self._outputs["overlays"], outputs.overlays):
            publisher.publish(message)
        self._outputs["state"].publish(outputs.state)
        with self._lock:
            self._frames_out += 1

    def _publish_diagnostics(self) -> None:
        if not self._active:
            return
        sync = self._inputs.synchroniser.counters
        counters = self._processor.counters
        latencies = list(counters.latencies)[-100:]
        level = DiagnosticStatus.OK
        message = "tracking"
        if counters.bad_input or self._input_errors:
            level, message = DiagnosticStatus.WARN, f"bad input: {self._last_error}"
        if self._processor.tracker.pose is None:
            level, message = max(level, DiagnosticStatus.WARN), "waiting for landmarks"
        image_qos = ", ".join(s.qos_profile.reliability.name.lower() for s in self._image_subscriptions)
        values = {
            "images received (view a, view b)": f"{sync.received_a}, {sync.received_b}",
            "frames paired": sync.paired, "frames out (state messages)": self._frames_out,
            "images lost by DDS (view a, view b)": f"{self._dds_lost[0].lost}, {self._dds_lost[1].lost}",
            "images not paired (view a, view b)": f"{sync.dropped_a}, {sync.dropped_b}",
            "queue policy": self._settings.queue_policy,
            "frames skipped (tracker busy)": self._skipped,
            "frames refused (queue full)": self._refused,
            "stamps out of order": sync.out_of_order, "sequences started (stamps jumped back)": counters.sequences,
            "frames waiting": self._work.qsize(), "image QoS (view a, view b)": image_qos,
            "ok": counters.ok, "initialising": counters.initialising, "lost": counters.lost,
            "bad input": counters.bad_input, "waiting for landmarks": counters.waiting,
            "last lost reason": counters.last_lost_reason or "none",
            **{f"image {name}": note for name, note in zip(("view a", "view b"), counters.image_notes)},
            "input errors": self._input_errors,
            "latency median (s)": f"{sorted(latencies)[len(latencies) // 2]:.4f}" if latencies else "n/a",
        }
        status = DiagnosticStatus(level=level, name=f"{self.get_fully_qualified_name()}: tracker", message=message,
                                  hardware_id="femtrack",
                                  values=[KeyValue(key=k, value=str(v)) for k, v in values.items()])
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        self._outputs["diagnostics"].publish(array)


def main(args=None) -> int:
    ours = (args or sys.argv)[1:]
    ours = ours[:ours.index("--ros-args")] if "--ros-args" in ours else ours
    if ours:
        print("usage: femtrack node [--ros-args -p NAME:=VALUE ... | --params-file FILE | -r __ns:=/NAMESPACE "
              f"| -r FROM:=TO]\n\nnode {topics.DEFAULT_NAMESPACE}/{NODE_NAME}; parameters:\n{help_text()}")
        return 0 if ours[0] in ("-h", "--help") else 2
    try:
        rclpy.init(args=args)
    except Exception as error:  # noqa: BLE001 - rcl's argument errors: one line, no traceback
        print(f"[ERROR] [{NODE_NAME}]: bad ROS arguments: {' '.join(str(error).split())}", file=sys.stderr)
        return 1
    node = None
    try:
        node = FemtrackNode()
        if node.get_parameter("autostart").value:
            if node.trigger_configure() != TransitionCallbackReturn.SUCCESS:
                return 1  # on_configure logged why
            node.trigger_activate()
        rclpy.spin(node)
    except ParameterError:
        return 1  # the node logged it
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RuntimeError as error:
        if not is_shutdown_race(error):
            raise
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
