"""The JTML biplane example (``../shared/data/jtml-biplane-tka``): tracking a femoral implant, checking JTML's poses.

``python -m femtrack_core.datasets.jtml`` (``make jtml``) tracks the femoral component
``STLs/femur0.stl`` through the 40 biplane frames with both tracker modes,
establishes the pose convention of JTML's reference poses
``Cam{1,2}/fem_poses.jts`` against the images, compares the two trackers and
writes ``docs/jtml/README.md`` (every number in it), overlays of our tracked
silhouette and our poses as CSV. See ``--help`` for the stated parameters.

World frame
-----------
Our world is the JTML calibrations' common frame: ``Camcal{1,2}.txt``
(:func:`femtrack_core.calibration_formats.read_camcal`, OpenCV pinhole
``x ~ K (R X + t)``, world mm; the world origin is ~1.3 m in front of each
source, presumably the calibration object).

Reference poses ``Cam{1,2}/fem_poses.jts``
------------------------------------------
``JT_EULER_312``: two header lines, then one row per time step (row ``i`` is
frame ``i``; the files have more rows than there are frames): ``x, y, z``
(mm), ``z_rot, x_rot, y_rot`` (deg). Each file is in **its own camera's
JointTrack frame**: origin at the X-ray source, x along image columns, y *up*
the image, z from the object towards the source (objects have z < 0), i.e.
the OpenCV camera frame with y and z negated (:data:`JT_TO_OPENCV`). JTML's
own reader (``jtsFunctions.read``) and renderer build the rotation as
``Rz(z_rot) Rx(x_rot) Ry(y_rot)`` (intrinsic z-x'-y'', "312"), implant model
frame (the STL's) to camera frame; :func:`jts_to_world` uses that.

The positions of both files are right: they agree with each other through the
calibrations and with the implant in the images. The rotations are not: the
command tests every Euler axis order (an extrinsic reading is the intrinsic
one of the reversed order), either direction, and a constant rotation offset
on the camera or on the model side, against the implant's orientation that
our tracker finds in the images; and, free of any convention, the angle the
implant turns between frames (a constant change of convention cannot change
it). ``docs/jtml/README.md`` has the numbers.

Tracking the implant
--------------------
* **Model**: the STL (73k triangles, not watertight) is reduced by quadric
  edge collapse (trimesh with ``fast-simplification``) to ``--mesh-faces``
  triangles and becomes a zero-mode
  :class:`~femtrack_core.ssm.ShapeModel` (a known shape: scale 1 in default
  mode), model origin at the vertex centroid (:class:`Implant`).
* **Polarity**: the metal is *dark* on these radiographs; the default mode's
  edge-polarity filter expects a bright object, so the images are inverted
  (``max - image``) before tracking (``--polarity dark``).
* **Masks** passed to :meth:`~femtrack_core.tracker.FemurTracker.track_images`:
  the circular field of view (:func:`fov_mask`: a circle fitted to the edge of
  the exposed disc of each camera's frame 0, shrunk by a margin) intersected with a thin band around
  the outline of the dark region that the predicted implant overlaps
  (:func:`implant_region`, :func:`outline_mask`; the threshold a quarter of
  the way from the grey level inside the predicted implant to that just
  outside it, :func:`level_threshold`). The band keeps the edges of the tibial
  component, the beads, bone and soft tissue out; the tracker's own band
  around the predicted silhouette and (default mode) its polarity test act
  inside it.
* **Support**: most of the implant's contour generators are
  folds inside its own projection (box cuts, pegs, the inner surface), which
  an X-ray of solid metal does not show; the tracker's ``min_support`` is set
  to ``--min-support`` accordingly.
* **Frame 0**: the landmarks file ``docs/jtml/landmarks_frame000.yaml``
  (:data:`IMPLANT_LANDMARK_NAMES`, read by
  :func:`femtrack_core.pose_export.read_landmarks`) and
  :meth:`~femtrack_core.tracker.FemurTracker.initialise`. The file was made by
  ``--write-landmarks``: the landmarks projected from the pose that
  :func:`search_pose` (a global search over all orientations, independent of
  JTML's rotations) and the default-mode tracker establish at frame 0.
"""
