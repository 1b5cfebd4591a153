"""``femtrack import FOLDER_A FOLDER_B ...``: a lab's own biplane sequence to an input bag.

Pairs the image files of two folders (view a, view b) by sorted file name
(the i-th file of each folder is frame i; both folders must hold the same
number), reads one calibration per view (:mod:`femtrack_core.calibration_formats`)
and the frame-0 landmark clicks (:func:`femtrack_core.pose_export.read_landmarks`,
names of the shape model: ``--model`` or the embedded default), and writes the
node's input bag (:func:`femtrack_ros.tools.sequence_bag.write_sequence_bag`): images
stamped ``--frame-period`` apart, the calibrations latched, the landmarks at
frame 0. ``femtrack track BAG -o OUT`` then tracks it.

Images: PNG and TIFF through PIL, DICOM (``.dcm``) through pydicom; grey, 8 or
16 bit (written as mono8 / mono16; other depths are rescaled to 16 bit).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from femtrack_core.calibration_formats import FORMATS, DEFAULT_PIXEL_SPACING_MM, read_calibration

IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".dcm")
#: Default time between frames, s.
DEFAULT_FRAME_PERIOD_S = 0.1


class ImportInputError(Exception):
    """A problem with the user's input, reported as one line."""


def read_image(path) -> np.ndarray:
    """A grey image file as a (H, W) uint8 or uint16 array.

    Raises
    ------
    ImportInputError
        If the file cannot be read or is not a grey image.
    """
    path = Path(path)
    try:
        if path.suffix.lower() == ".dcm":
            import pydicom

            array = pydicom.dcmread(path).pixel_array
        else:
            from PIL import Image

            with Image.open(path) as image:
                array = np.asarray(image)
    except Exception as error:  # PIL and pydicom raise many types for a bad file
        raise ImportInputError(f"{path}: cannot read the image ({error})") from None
    if array.ndim == 3 and array.shape[2] in (3, 4) and np.all(array[..., 0] == array[..., 1]) \
            and np.all(array[..., 1] == array[..., 2]):
        array = array[..., 0]  # grey stored as RGB(A)
    if array.ndim != 2:
        raise ImportInputError(f"{path}: expected a grey image, got shape {array.shape}")
    if array.dtype in (np.uint8, np.uint16):
        return array
    # Signed or float images (some DICOM, 32-bit TIFF): rescale the range to 16 bit.
    array = array.astype(float)
    span = float(array.max() - array.min())
    return np.zeros(array.shape, np.uint16) if span == 0 else np.round(
        (array - array.min()) / span * 65535).astype(np.uint16)


def image_files(folder) -> list[Path]:
    """The image files of a folder, sorted by name."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ImportInputError(f"{folder}: not a folder")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise ImportInputError(f"{folder}: no image files ({', '.join(IMAGE_SUFFIXES)})")
    return files


def import_sequence(folder_a, folder_b, calibration_a, calibration_b, landmarks, output, *,
                    format: str = "camcal", frame_period_s: float = DEFAULT_FRAME_PERIOD_S,
                    pixel_spacing_mm: float = DEFAULT_PIXEL_SPACING_MM, model_path=None) -> int:
    """Write the input bag; returns the number of frames.

    Raises
    ------
    ImportInputError
        For any problem with the inputs (the message names the file and the reason).
    """
    from femtrack_core.pose_export import read_landmarks
    from femtrack_core.ssm import ShapeModel, default_model
    from femtrack_ros.tools.sequence_bag import START_NS, SequenceFrame, write_sequence_bag

    if not frame_period_s > 0:
        raise ImportInputError(f"--frame-period: expected a time > 0 s, got {frame_period_s}")
    files_a, files_b = image_files(folder_a), image_files(folder_b)
    if len(files_a) != len(files_b):
        raise ImportInputError(f"expected as many images in {folder_a} as in {folder_b}, "
                           f"got {len(files_a)} and {len(files_b)}")
    first = [read_image(files_a[0]), read_image(files_b[0])]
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
        model = ShapeModel.load(model_path) if model_path else default_model()
        clicks_a, clicks_b = read_landmarks(landmarks, model.landmark_names)
    except (ValueError, OSError) as error:
        raise ImportInputError(str(error)) from None
    period_ns = int(round(frame_period_s * 1e9))
    frames = []
    for index, (path_a, path_b) in enumerate(zip(files_a, files_b)):
        images = first if index == 0 else [read_image(path_a), read_image(path_b)]
        for path, image, view in zip((path_a, path_b), images, views):
            if (image.shape[1], image.shape[0]) != view.image_size:
                raise ImportInputError(f"{path}: image size {(image.shape[1], image.shape[0])} differs from "
                                   f"the calibration's {view.image_size}")
        frames.append(SequenceFrame(START_NS + index * period_ns, tuple(images)))
    if Path(output).exists():
        raise ImportInputError(f"{output}: already exists; choose a new bag directory")
    write_sequence_bag(output, tuple(views), frames, model.landmark_names, clicks_a, clicks_b)
    return len(frames)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="femtrack import", description=__doc__.splitlines()[0])
    parser.add_argument("folder_a", help="images of view a (sorted by name: frame order)")
    parser.add_argument("folder_b", help="images of view b")
    parser.add_argument("--calibration-a", required=True, help="calibration file of view a")
    parser.add_argument("--calibration-b", required=True, help="calibration file of view b")
    parser.add_argument("--landmarks", required=True, help="frame-0 clicks: CSV or YAML (name, view, u, v)")
    parser.add_argument("-o", "--output", required=True, help="new bag directory")
    parser.add_argument("--format", choices=FORMATS, default="camcal", help="calibration format (default camcal)")
    parser.add_argument("--frame-period", type=float, default=DEFAULT_FRAME_PERIOD_S,
                        help=f"time between frames, s (default {DEFAULT_FRAME_PERIOD_S})")
    parser.add_argument("--pixel-spacing", type=float, default=DEFAULT_PIXEL_SPACING_MM,
                        help=f"detector pitch for formats without one, mm (default {DEFAULT_PIXEL_SPACING_MM})")
    parser.add_argument("--model", default=None, help="shape model .npz whose landmark names the clicks use "
                                                       "(default: the embedded model)")
    arguments = parser.parse_args(argv)
    try:
        count = import_sequence(arguments.folder_a, arguments.folder_b, arguments.calibration_a,
                                arguments.calibration_b, arguments.landmarks, arguments.output,
                                format=arguments.format, frame_period_s=arguments.frame_period,
                                pixel_spacing_mm=arguments.pixel_spacing, model_path=arguments.model)
    except ImportInputError as error:
        print(f"femtrack import: {error}", file=sys.stderr)
        return 1
    print(f"wrote {arguments.output}: {count} frame pairs")
    return 0


if __name__ == "__main__":
    sys.exit(main())
