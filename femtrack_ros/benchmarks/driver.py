"""One protocol sequence through the product path: what the validation and speed benchmarks measure.

Each frame of a :class:`~femtrack_core.validation.protocol.Sequence` is fed
as the node receives it: calibrations and the frame-0 landmark clicks as
messages, then each frame's two ``sensor_msgs/Image`` messages into the
node's :class:`~femtrack_ros.processing.InputAssembler` and
:class:`~femtrack_ros.processing.FrameProcessor` (built from a
:class:`~femtrack_ros.parameters.NodeConfig`, as the node and ``femtrack
track`` build them), and every output message is serialised as ``publish``
would (CDR). Only DDS itself is left out. The end-to-end time of a frame runs
from its two images being handed over to its last output serialised.
"""

from __future__ import annotations

import time

import numpy as np
from rclpy.serialization import serialize_message
from std_msgs.msg import Header

from femtrack.msg import TrackerState

from femtrack_core.anatomy import model_anatomical_frame
from femtrack_core.ssm import ShapeModel
from femtrack_core.validation.evaluation import pose_error, signed_surface_distances, summarise_distances
from femtrack_ros.conversions import IMAGE_ENCODINGS, array_to_image, arrays_to_landmarks, ns_to_stamp, view_to_calibration
from femtrack_ros.parameters import NodeConfig
from femtrack_ros.processing import FrameProcessor, InputAssembler

#: Stages of a frame's time (:func:`run_sequence`).
STAGES = ("contours", "matching", "optimiser", "messages", "publish")

_ENCODING = {dtype: name for name, dtype in IMAGE_ENCODINGS.items()}
#: TrackerState status value -> name ("OK", "LOST", ...).
STATUS_NAMES = {getattr(TrackerState, name): name[len("STATUS_"):] for name in dir(TrackerState)
                if name.startswith("STATUS_")}
#: Stamp of frame 0 (the clicks carry it), ns.
_FIRST_STAMP_NS = 1_000_000_000


def run_sequence(sequence, model: ShapeModel, config: NodeConfig, *, clicks: bool = True, anatomical_frame=None,
                 progress=None) -> dict:
    """Feed one sequence through the node's processing path; per-frame timings, errors and statuses.

    Parameters
    ----------
    sequence : femtrack_core.validation.protocol.Sequence
    model : ShapeModel
        The tracked model (the patient's CT shape or an SSM; a left one is
        mirrored by the tracker for a right knee, as the node does).
    config : NodeConfig
        The node's parameters (``model_path`` is ignored: ``model`` is tracked).
    clicks : bool
        Send the sequence's frame-0 clicks (``False``: none, the tracker finds the femur itself, with
        ``initialisation: auto``).
    anatomical_frame : SimilarityTransform, optional
        Anatomical frame -> model frame of a model that carries no anatomy
        (a mesh, tracked as it is): the errors are measured in it. Default:
        :func:`~femtrack_core.anatomy.model_anatomical_frame` of the tracked instance.
    progress : callable, optional
        Called after every frame.

    Returns
    -------
    run : dict (JSON-serialisable)
        Per frame: ``end_to_end_s``, ``cpu_s`` (CPU time of the process over
        the same span, all threads: what the frame costs, whatever else the
        machine runs), ``elapsed_s`` (the tracker's own time),
        ``stages`` {stage: s}, ``errors`` (deg, deg, deg, mm, mm, mm; the pose
        error in the true anatomical frame), ``lost``, ``status`` (the
        state's status name), ``reasons`` (the lost reason or the state's
        message), ``support`` and ``region_agreement`` per view, ``determinacy_mm``
        (:attr:`~femtrack_core.loss_detection.Determinacy.rise_mm`), ``mean_distance_mm``, ``scale``,
        ``predicted_sd`` (mm, mm, mm, deg, deg, deg; 0 where not estimated),
        ``pose`` (the tracked ``[s R | t]``, (3, 4) row by row, mm),
        ``initialisation`` (:attr:`~femtrack_core.frame_result.FrameResult.initialisation`:
        how the tracker found the femur itself in this frame, ``""`` if it did not), each
        ``None`` on a frame that was not tracked (``BAD_INPUT``,
        ``WAITING_FOR_LANDMARKS``: refused clicks); and ``initial_error``
        (6,) of the landmark initialisation and ``surface``
        (:func:`~femtrack_core.validation.evaluation.summarise_distances` of
        the shape fitted at initialisation against the true femur), ``None``
        if it never initialised.
    """
    processor = FrameProcessor.from_config(config, model)
    assembler = InputAssembler.from_config(config)
    if clicks:
        processor.set_landmarks(arrays_to_landmarks(model.landmark_names, *sequence.clicks,
                                                    Header(stamp=ns_to_stamp(_FIRST_STAMP_NS), frame_id="world")))
    patient = sequence.patient
    run = {"end_to_end_s": [], "cpu_s": [], "elapsed_s": [], "stages": {stage: [] for stage in STAGES}, "errors": [],
           "lost": [], "status": [], "reasons": [], "support": [], "region_agreement": [], "determinacy_mm": [],
           "mean_distance_mm": [],
           "scale": [], "predicted_sd": [],
           "pose": [], "initialisation": [], "initial_error": None, "surface": None}
    calibrated = [None, None]  # projection matrix of each view's last calibration message
    for frame in sequence.frames:
        stamp = ns_to_stamp(_FIRST_STAMP_NS + int(round(frame.stamp * 1e9)))
        # A calibration message whenever a view changes (the static protocol turns the rig every frame).
        for index, view in enumerate(frame.views):
            projection = view.as_projection_matrix()
            if calibrated[index] is None or not np.array_equal(projection, calibrated[index]):
                assembler.add_calibration(index, view_to_calibration(view, Header(stamp=stamp, frame_id="world")))
                calibrated[index] = projection
        header = Header(stamp=stamp, frame_id="view")
        messages = [array_to_image(image, _ENCODING[np.dtype(image.dtype)], header) for image in frame.images]
        # Step 1: two images in (as the subscriptions hand them over).
        started, cpu_started = time.perf_counter(), time.process_time()
        paired = assembler.add_image(0, messages[0], time.monotonic())
        paired += assembler.add_image(1, messages[1], time.monotonic())
        if len(paired) != 1:
            raise RuntimeError(f"frame {frame.index}: expected one paired frame, got {len(paired)}")
        # Step 2: the node's processing (conversion, contours, tracking, output messages).
        outputs = processor.process(paired[0])
        processed = time.perf_counter()
        # Step 3: what publish() costs on top: CDR serialisation of every output.
        for message in (outputs.state, outputs.pose, outputs.pose_with_covariance, outputs.pose_anatomical,
                        outputs.transforms, *outputs.silhouettes, *outputs.overlays, outputs.mesh):
            if message is not None:
                serialize_message(message)
        finished, cpu_finished = time.perf_counter(), time.process_time()
        result = processor.last_result
        status = STATUS_NAMES.get(outputs.state.status, str(outputs.state.status))
        run["end_to_end_s"].append(finished - started)
        run["cpu_s"].append(cpu_finished - cpu_started)
        run["status"].append(status)
        if result is None:
            # Not tracked (the clicks refused, BAD_INPUT, or still waiting for valid ones): no pose to judge.
            run["reasons"].append(outputs.state.message)
            for key in ("elapsed_s", "errors", "lost", "support", "region_agreement", "determinacy_mm",
                        "mean_distance_mm", "scale", "pose", "predicted_sd", "initialisation"):
                run[key].append(None)
            for stage in STAGES:
                run["stages"][stage].append(None)
            if progress is not None:
                progress()
            continue
        run["reasons"].append(result.lost_reason if result.lost else outputs.state.message)
        # The model tracked: the given one or, for the other knee, its mirror image.
        tracked = processor.tracker.model
        frame_of = (model_anatomical_frame(tracked, result.shape_weights) if anatomical_frame is None
                    else anatomical_frame)
        if run["initial_error"] is None and processor.last_initialisation is not None:
            initial = processor.last_initialisation
            run["initial_error"] = pose_error(initial.pose, frame.true_pose, estimate_frame=frame_of,
                                              truth_frame=patient.anatomical_frame).tolist()
            # The shape is fitted at initialisation and then fixed (paper Sect. 2.3).
            fitted = result.pose.apply(tracked.instance(result.shape_weights))
            truth = patient.whole_femur.copy()
            truth.apply_transform((frame.true_pose * patient.rest_pose.inverse()).as_matrix())
            run["surface"] = summarise_distances(signed_surface_distances(fitted, truth))
        timings = result.timings
        run["elapsed_s"].append(result.elapsed)
        run["stages"]["contours"].append(timings["contours"])
        run["stages"]["matching"].append(timings["matching"])
        run["stages"]["optimiser"].append(timings["optimiser"])
        run["stages"]["messages"].append(processed - started - timings["contours"] - result.elapsed)
        run["stages"]["publish"].append(finished - processed)
        run["errors"].append(pose_error(result.pose, frame.true_pose, estimate_frame=frame_of,
                                        truth_frame=patient.anatomical_frame).tolist())
        run["lost"].append(bool(result.lost))
        # The loss tests' evidence per view (NaN where not measured -> None in JSON).
        run["support"].append([None if not np.isfinite(v) else float(v) for v in result.support])
        run["region_agreement"].append([None if not np.isfinite(v) else float(v) for v in result.region_agreement])
        rise = result.determinacy.rise_mm
        run["determinacy_mm"].append(float(rise) if np.isfinite(rise) else None)
        run["mean_distance_mm"].append(float(result.mean_distance))
        run["scale"].append(float(result.pose.scale))
        run["pose"].append(result.pose.as_matrix()[:3].ravel().tolist())
        run["initialisation"].append(result.initialisation)
        sd = np.sqrt(np.clip(np.diag(result.covariance), 0.0, None))
        run["predicted_sd"].append(np.concatenate([sd[:3], np.degrees(sd[3:])]).tolist())
        if progress is not None:
            progress()
    return run
