"""The JTML biplane example (``../shared/data/jtml-biplane-tka``): tracking a femoral implant, checking JTML's poses.

``python -m femtrack_ros.benchmarks.jtml`` (``make jtml``) tracks the femoral component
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

The positions of both files agree with each other through the calibrations
and with the implant in the images. The rotations do not agree with ours
under any reading tried (every Euler axis order, either direction, a constant
offset on the camera or the model side), nor in the angle the implant turns
between frames, which no change of convention alters. Why is unresolved;
``docs/jtml/README.md`` has the numbers, and only positions are compared.

Tracking the implant
--------------------
``python -m femtrack_ros.benchmarks.jtml`` (``make jtml``) runs the product
path: ``femtrack import`` (the frames, the Camcal calibrations, the frame-0
clicks, the STL with its landmarks ``docs/jtml/femur0_landmarks.yaml``) and
``femtrack track -p model_path:=.../femur0.stl -p model_landmarks:=...
-p silhouette:=outer`` in each mode. There is no JTML-specific image code:
polarity, field of view and intensity are the tracker's own
(:mod:`femtrack_core.imaging`). This package keeps what is JTML's: its files
and conventions (:mod:`~femtrack_core.datasets.jtml.data`), the implant's
landmark rule (:mod:`~femtrack_core.datasets.jtml.implant`), the comparison
with JTML's poses (:mod:`~femtrack_core.datasets.jtml.comparison`) and the
report (:mod:`~femtrack_core.datasets.jtml.report`).
"""
