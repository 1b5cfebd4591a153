"""``femtrack import FOLDER_A FOLDER_B ...``: a lab's own biplane sequence to an input bag.

Pairs the frames of two views (view a, view b): each is a folder of image
files in natural order (``2`` before ``10``) or one multi-frame file (cine
DICOM, multi-page TIFF); frame i of each view is frame i, and both views must
have the same number. It reads one calibration per view
(:mod:`femtrack_core.calibration_formats`) and, if given, the frame-0
landmark clicks (:func:`femtrack_core.pose_export.read_landmarks`, names of
the shape model: ``--model`` (``.npz``, or a mesh with ``--model-landmarks``)
or the embedded default), and writes the node's input bag
(:func:`femtrack_ros.tools.sequence_bag.write_sequence_bag`): images stamped
``--frame-period`` apart, the calibrations latched, the landmarks at frame 0.
``femtrack track BAG -o OUT`` then tracks it.

Images (:mod:`femtrack_core.image_files`): PNG and TIFF through PIL, DICOM
(``.dcm``) through pydicom, ``MONOCHROME1`` inverted to ``MONOCHROME2``;
grey values as stored (mono8, mono16, or 32FC1 for signed and float data),
never rescaled.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from femtrack_core.calibration_formats import DEFAULT_PIXEL_SPACING_MM, FORMATS, read_calibration
from femtrack_core.image_files import image_files, read_frames

#: Default time between frames, s.
DEFAULT_FRAME_PERIOD_S = 0.1


class ImportInputError(Exception):
    """A problem with the user's input, reported as one line."""


def view_frames(source) -> list:
    """A view's frames: the frames of every image file of a folder (natural order), or of one file.

    Returns a list of ``(path, frame number in the file, lazy reader)``; the
    images are read when written, so a long sequence is never all in memory.
    """
    source = Path(source)
    try:
        files = image_files(source) if source.is_dir() else [source]
        entries = []
        for path in files:
            if not path.is_file():
                raise ValueError(f"{path}: not an image file or a folder of them")
            count = len(read_frames(path)) if _may_hold_frames(path) else 1
            entries += [(path, index) for index in range(count)]
    except ValueError as error:
        raise ImportInputError(str(error)) from None
    return entries


def _may_hold_frames(path: Path) -> bool:
    return path.suffix.lower() in (".dcm", ".tif", ".tiff")


def _read(entry) -> np.ndarray:
    path, index = entry
    try:
        return read_frames(path)[index]
    except ValueError as error:
        raise ImportInputError(str(error)) from None


def import_sequence(source_a, source_b, calibration_a, calibration_b, landmarks, output, *,
                    format: str = "camcal", frame_period_s: float = DEFAULT_FRAME_PERIOD_S,
                    pixel_spacing_mm: float = DEFAULT_PIXEL_SPACING_MM, model_path=None,
                    model_landmarks=None) -> int:
    """Write the input bag; returns the number of frames.

    Parameters
    ----------
    source_a, source_b : path
        Each view's folder of images, or one multi-frame file.
    calibration_a, calibration_b : path
    landmarks : path or None
        Frame-0 clicks (CSV or YAML: name, view, u, v); ``None``: none in the bag.
    output : path
        New bag directory.
    model_path, model_landmarks : path, optional
        The shape model whose landmark names the clicks use (``.npz``, or a
        mesh with its landmarks YAML); default: the embedded model.

    Raises
    ------
    ImportInputError
        For any problem with the inputs (the message names the file and the reason).
    """
    from femtrack_core.pose_export import read_landmarks
    from femtrack_core.ssm import default_model, load_model
    from femtrack_ros.tools.sequence_bag import START_NS, SequenceFrame, write_sequence_bag

    if not frame_period_s > 0:
        raise ImportInputError(f"--frame-period: expected a time > 0 s, got {frame_period_s}")
    if Path(output).exists():
        raise ImportInputError(f"{output}: already exists; choose a new bag directory")
    frames_a, frames_b = view_frames(source_a), view_frames(source_b)
    if len(frames_a) != len(frames_b):
        raise ImportInputError(f"expected as many frames in {source_a} as in {source_b}, "
                               f"got {len(frames_a)} and {len(frames_b)}")
    first = [_read(frames_a[0]), _read(frames_b[0])]
    views = []
    for path, image in zip((calibration_a, calibration_b), first):
        try:
            view = read_calibration(path, format, pixel_spacing_mm=pixel_spacing_mm,
                                    image_size=(image.shape[1], image.shape[0]))
        except ValueError as error:
            raise ImportInputError(str(error)) from None
        if view.image_size != (image.shape[1], image.shape[0]):
            raise ImportInputError(f"{path}: calibration image size {view.image_size} differs from the images' "
                                   f"{(image.shape[1], image.shape[0])}")
        views.append(view)
    try:
        model = load_model(model_path, model_landmarks) if model_path else default_model()
        clicks = read_landmarks(landmarks, model.landmark_names) if landmarks else None
    except (ValueError, OSError) as error:
        raise ImportInputError(str(error)) from None
    period_ns = int(round(frame_period_s * 1e9))

    def frames():
        for index, (entry_a, entry_b) in enumerate(zip(frames_a, frames_b)):
            images = first if index == 0 else [_read(entry_a), _read(entry_b)]
            for (path, _), image, view in zip((entry_a, entry_b), images, views):
                if (image.shape[1], image.shape[0]) != view.image_size:
                    raise ImportInputError(f"{path}: image size {(image.shape[1], image.shape[0])} differs from "
                                           f"the calibration's {view.image_size}")
            yield SequenceFrame(START_NS + index * period_ns, tuple(images))

    write_sequence_bag(output, tuple(views), frames(), model.landmark_names, *(clicks or (None, None)))
    return len(frames_a)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="femtrack import", description=__doc__.splitlines()[0])
    parser.add_argument("view_a", help="view a: a folder of images (natural order: frame order) or one "
                                       "multi-frame file (cine DICOM, multi-page TIFF)")
    parser.add_argument("view_b", help="view b: the same")
    parser.add_argument("--calibration-a", required=True, help="calibration file of view a")
    parser.add_argument("--calibration-b", required=True, help="calibration file of view b")
    parser.add_argument("--landmarks", default=None,
                        help="frame-0 clicks: CSV or YAML (name, view, u, v); without them the tracker waits "
                             "for landmarks or an initial pose")
    parser.add_argument("-o", "--output", required=True, help="new bag directory")
    parser.add_argument("--format", choices=FORMATS, default="camcal", help="calibration format (default camcal)")
    parser.add_argument("--frame-period", type=float, default=DEFAULT_FRAME_PERIOD_S,
                        help=f"time between frames, s (default {DEFAULT_FRAME_PERIOD_S})")
    parser.add_argument("--pixel-spacing", type=float, default=DEFAULT_PIXEL_SPACING_MM,
                        help=f"detector pitch for formats without one, mm (default {DEFAULT_PIXEL_SPACING_MM})")
    parser.add_argument("--model", default=None, help="shape model whose landmark names the clicks use: .npz, or "
                                                       "a mesh (.stl, .ply, .obj) with --model-landmarks "
                                                       "(default: the embedded model)")
    parser.add_argument("--model-landmarks", default=None,
                        help="for a mesh --model: YAML of its landmarks, name: [x, y, z] mm")
    arguments = parser.parse_args(argv)
    try:
        count = import_sequence(arguments.view_a, arguments.view_b, arguments.calibration_a,
                                arguments.calibration_b, arguments.landmarks, arguments.output,
                                format=arguments.format, frame_period_s=arguments.frame_period,
                                pixel_spacing_mm=arguments.pixel_spacing, model_path=arguments.model,
                                model_landmarks=arguments.model_landmarks)
    except ImportInputError as error:
        print(f"femtrack import: {error}", file=sys.stderr)
        return 1
    print(f"wrote {arguments.output}: {count} frame pairs")
    return 0


if __name__ == "__main__":
    sys.exit(main())
