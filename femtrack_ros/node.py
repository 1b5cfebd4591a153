"""``femtrack_node``: the lifecycle node that tracks the femur live.

Lifecycle: *configure* reads the parameters, loads the SSM and creates the
publishers, subscriptions, reset service and diagnostics; *activate* starts
tracking (messages received while inactive are ignored); *deactivate* stops
it and clears waiting frames; *cleanup* destroys everything configure made.
With ``autostart`` (default) the node configures and activates itself.

Image callbacks only pair messages (:class:`~femtrack_ros.sync.PairSynchroniser`)
and queue the pair; a worker thread tracks frames in order, so a slow frame
(the GA at t = 0) never makes DDS drop images. Every paired frame yields one
``/femtrack/state``; a frame that cannot be queued (``max_pending_frames``)
still gets its state, with status LOST and the reason.

Run: ``femtrack node [--ros-args -p mode:=paper ...]``, ``python -m femtrack_ros.node``
or, on a full ROS install, ``ros2 run femtrack femtrack_node``.
"""

from __future__ import annotations

import queue
import sys
import threading
import time

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.executors import ExternalShutdownException
from rclpy.lifecycle import Node as LifecycleNode
from rclpy.lifecycle import State, TransitionCallbackReturn
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, Image
from std_srvs.srv import Trigger
from visualization_msgs.msg import Marker

from femtrack.msg import Landmarks, Silhouette, TrackerState, XRayCalibration
from femtrack_ros import topics
from femtrack_ros.conversions import ConversionError
from femtrack_ros.parameters import PARAMETERS, NodeConfig
from femtrack_ros.processing import FrameOutputs, FrameProcessor, InputAssembler, PairedFrame

NODE_NAME = "femtrack_node"


class FemtrackNode(LifecycleNode):
    """Tracks the femur from two calibrated views and landmark clicks (see the module docstring)."""

    def __init__(self, **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        for name, (default, description, ranges) in PARAMETERS.items():
            self.declare_parameter(name, default, ParameterDescriptor(description=description, **ranges))
        self._config: NodeConfig | None = None
        self._processor: FrameProcessor | None = None
        self._inputs: InputAssembler | None = None
        self._lock = threading.Lock()
        self._work: queue.Queue = queue.Queue()
        self._worker: threading.Thread | None = None
        self._active = False
        self._input_subscriptions = []
        self._reset_service = None
        self._diagnostics_timer = None
        self._outputs = {}
        self._input_errors = 0
        self._frames_out = 0
        self._last_error = ""

    # ------------------------------------------------------------- lifecycle
    def on_configure(self, state: State) -> TransitionCallbackReturn:
        try:
            values = {name: self.get_parameter(name).value for name in PARAMETERS if name != "autostart"}
            self._config = NodeConfig(**values)
            self._processor = FrameProcessor.from_config(self._config)
        except (ValueError, OSError) as error:
            self.get_logger().error(f"configure failed: {error}")
            return TransitionCallbackReturn.FAILURE
        self._inputs = InputAssembler.from_config(self._config)
        model = self._processor.tracker.model
        self._create_entities()
        self._worker = threading.Thread(target=self._work_loop, name="femtrack-tracker", daemon=True)
        self._worker.start()
        self.get_logger().info(f"configured: {self._config.mode} mode, model with {model.n_vertices} vertices and "
                               f"{model.n_modes} modes")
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
    def _create_entities(self) -> None:
        config = self._config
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
            "mesh": self.create_lifecycle_publisher(
                Marker, topics.MESH, QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                                                durability=DurabilityPolicy.TRANSIENT_LOCAL)),
            "diagnostics": self.create_lifecycle_publisher(DiagnosticArray, topics.DIAGNOSTICS, 10),
        }
        image_qos = topics.IMAGE_QOS_CHOICES[config.image_qos]
        calibration_qos = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE,
                                     durability=DurabilityPolicy.TRANSIENT_LOCAL
                                     if config.calibration_durability == "transient_local"
                                     else DurabilityPolicy.VOLATILE)
        calibration_type = XRayCalibration if config.calibration_type == "xray" else CameraInfo
        self._input_subscriptions = [
            self.create_subscription(Image, topics.IMAGE_A, lambda m: self._on_image(0, m), image_qos),
            self.create_subscription(Image, topics.IMAGE_B, lambda m: self._on_image(1, m), image_qos),
            self.create_subscription(calibration_type, topics.CALIBRATION_A,
                                     lambda m: self._on_calibration(0, m), calibration_qos),
            self.create_subscription(calibration_type, topics.CALIBRATION_B,
                                     lambda m: self._on_calibration(1, m), calibration_qos),
            self.create_subscription(Landmarks, topics.LANDMARKS, self._on_landmarks, topics.RELIABLE_INPUT_QOS),
            self.create_subscription(PoseWithCovarianceStamped, topics.INITIAL_POSE, self._on_initial_pose,
                                     topics.RELIABLE_INPUT_QOS),
        ]
        self._reset_service = self.create_service(Trigger, topics.RESET_SERVICE, self._on_reset)
        self._diagnostics_timer = self.create_timer(1.0, self._publish_diagnostics)

    def _teardown(self) -> None:
        self._active = False
        if self._worker is not None:
            self._work.put(None)
            self._worker.join(timeout=30.0)
            self._worker = None
        for subscription in self._input_subscriptions:
            self.destroy_subscription(subscription)
        self._input_subscriptions = []
        if self._reset_service is not None:
            self.destroy_service(self._reset_service)
            self.destroy_timer(self._diagnostics_timer)
            self._reset_service = self._diagnostics_timer = None
        for publisher in self._flat_publishers():
            self.destroy_publisher(publisher)
        self._outputs = {}

    def _flat_publishers(self):
        for value in self._outputs.values():
            yield from (value if isinstance(value, tuple) else (value,))

    # ------------------------------------------------------------- callbacks
    def _on_image(self, view: int, message: Image) -> None:
        if not self._active:
            return
        with self._lock:
            for frame in self._inputs.add_image(view, message, time.monotonic()):
                # A full queue still yields the frame's state, in order, from the
                # worker; a refused frame waits without its images (bounded memory).
                if self._work.qsize() >= self._config.max_pending_frames:
                    self._work.put(("refused", PairedFrame(frame.stamp_ns, (), (), frame.received)))
                else:
                    self._work.put(("frame", frame))

    def _on_calibration(self, view: int, message) -> None:
        try:
            with self._lock:
                self._inputs.add_calibration(view, message)
        except ConversionError as error:
            self._report_input_error(f"{(topics.CALIBRATION_A, topics.CALIBRATION_B)[view]}: {error}")

    def _on_landmarks(self, message: Landmarks) -> None:
        if self._active:
            self._work.put(("landmarks", message))

    def _on_initial_pose(self, message: PoseWithCovarianceStamped) -> None:
        if self._active:
            self._work.put(("initial_pose", message))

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
        if kind == "landmarks":
            self._processor.set_landmarks(item[1])
        elif kind == "initial_pose":
            self._processor.set_initial_pose(item[1])
        elif kind == "reset":
            self._processor.reset()
            self.get_logger().info("reset: waiting for landmarks or an initial pose")
        elif kind == "refused":
            self._publish(self._processor.refused(
                item[1], f"frame not processed: {self._config.max_pending_frames} frames already waiting"))
        else:
            outputs = self._processor.process(item[1])
            if outputs.state.status == TrackerState.STATUS_BAD_INPUT:
                self._report_input_error(outputs.state.message)
            self._publish(outputs)

    def _publish(self, outputs: FrameOutputs) -> None:
        if outputs.pose is not None:
            self._outputs["pose"].publish(outputs.pose)
        if outputs.pose_with_covariance is not None:
            self._outputs["pose_with_covariance"].publish(outputs.pose_with_covariance)
        for publisher, message in zip(self._outputs["silhouettes"], outputs.silhouettes):
            publisher.publish(message)
        for publisher, message in zip(self._outputs["overlays"], outputs.overlays):
            publisher.publish(message)
        if outputs.mesh is not None:
            self._outputs["mesh"].publish(outputs.mesh)
        self._outputs["state"].publish(outputs.state)
        self._frames_out += 1

    def _publish_diagnostics(self) -> None:
        if not self._active:
            return
        sync = self._inputs.synchroniser.counters
        counters = self._processor.counters
        latencies = counters.latencies[-100:]
        level = DiagnosticStatus.OK
        message = "tracking"
        if counters.bad_input or self._input_errors:
            level, message = DiagnosticStatus.WARN, f"bad input: {self._last_error}"
        if self._processor.tracker.pose is None:
            level, message = max(level, DiagnosticStatus.WARN), "waiting for landmarks"
        values = {
            "images received (view a, view b)": f"{sync.received_a}, {sync.received_b}",
            "frames paired": sync.paired, "frames out (state messages)": self._frames_out,
            "images not paired (view a, view b)": f"{sync.dropped_a}, {sync.dropped_b}",
            "stamps out of order": sync.out_of_order, "frames waiting": self._work.qsize(),
            "ok": counters.ok, "initialising": counters.initialising, "lost": counters.lost,
            "bad input": counters.bad_input, "waiting for landmarks": counters.waiting,
            "last lost reason": counters.last_lost_reason or "none",
            "input errors": self._input_errors,
            "latency median (s)": f"{sorted(latencies)[len(latencies) // 2]:.4f}" if latencies else "n/a",
        }
        status = DiagnosticStatus(level=level, name=f"{NODE_NAME}: tracker", message=message,
                                  hardware_id="femtrack",
                                  values=[KeyValue(key=k, value=str(v)) for k, v in values.items()])
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        self._outputs["diagnostics"].publish(array)


def main(args=None) -> int:
    ours = (args or sys.argv)[1:]
    ours = ours[:ours.index("--ros-args")] if "--ros-args" in ours else ours
    if ours:
        print("usage: femtrack node [--ros-args -p NAME:=VALUE ... | --params-file FILE | -r FROM:=TO]\n\n"
              "parameters:\n" + "\n".join(f"  {name} (default {default!r}): {text}"
                                         for name, (default, text, _) in PARAMETERS.items()))
        return 0 if ours[0] in ("-h", "--help") else 2
    rclpy.init(args=args)
    node = FemtrackNode()
    try:
        if node.get_parameter("autostart").value:
            node.trigger_configure()
            node.trigger_activate()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
