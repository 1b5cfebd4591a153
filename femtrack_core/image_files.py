"""Radiograph files: PNG, TIFF and DICOM (single- and multi-frame) to grey arrays, frames in order.

* Grey values are kept as stored (8 or 16 bit unsigned; signed and float
  data as float32): no rescaling by the minimum and maximum, which one hot
  pixel would ruin (:class:`~femtrack_core.imaging.IntensityWindow` reads
  the robust range later).
* DICOM ``MONOCHROME1`` (minimum value displayed white) is inverted to the
  ``MONOCHROME2`` convention (minimum black) over the stored bit range, so
  that "bright" means the same for every file; the polarity of what is
  shown (bone dark or bright) is the tracker's business
  (``image_polarity``).
* A multi-frame DICOM (cine, ``NumberOfFrames`` > 1) or a multi-page TIFF is
  a sequence of frames.
* Files sort in natural order (``frame2`` before ``frame10``).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

#: Image file suffixes :func:`read_frames` reads.
IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".dcm")


def natural_key(path) -> tuple:
    """Sort key of a file name with its digit runs compared as numbers (``2`` before ``10``)."""
    name = Path(path).name
    return tuple((0, int(part), part) if part.isdigit() else (1, 0, part.lower())
                 for part in re.split(r"(\d+)", name) if part)


def image_files(folder) -> list[Path]:
    """The image files of a folder (:data:`IMAGE_SUFFIXES`), in natural order.

    Raises
    ------
    ValueError
        If ``folder`` is not a folder or holds no image file.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise ValueError(f"folder: expected a folder of images, got {str(folder)!r}")
    files = sorted((p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES), key=natural_key)
    if not files:
        raise ValueError(f"folder: no image files ({', '.join(IMAGE_SUFFIXES)}) in {str(folder)!r}")
    return files


def read_frames(path) -> list[np.ndarray]:
    """The frames of one image file, each a (H, W) grey array (uint8, uint16 or float32).

    Raises
    ------
    ValueError
        If the file cannot be read or is not a grey image.
    """
    path = Path(path)
    try:
        if path.suffix.lower() == ".dcm":
            frames = _dicom_frames(path)
        else:
            frames = _pillow_frames(path)
    except ValueError:
        raise
    except Exception as error:  # noqa: BLE001 - PIL and pydicom raise many types for a bad file
        raise ValueError(f"{path}: cannot read the image ({' '.join(str(error).split())})") from None
    return [_grey(path, frame) for frame in frames]


def read_mask(path) -> np.ndarray:
    """A field-of-view mask image: non-zero pixels are exposed, (H, W) bool.

    Raises
    ------
    ValueError
        If the file holds more than one frame or no exposed pixel.
    """
    frames = read_frames(path)
    if len(frames) != 1:
        raise ValueError(f"{path}: expected one mask image, got {len(frames)} frames")
    mask = frames[0] != 0
    if not mask.any():
        raise ValueError(f"{path}: the mask has no exposed (non-zero) pixel")
    return mask


def _dicom_frames(path: Path) -> list[np.ndarray]:
    import pydicom

    dataset = pydicom.dcmread(path)
    pixels = dataset.pixel_array
    n_frames = int(getattr(dataset, "NumberOfFrames", 1) or 1)
    samples = int(getattr(dataset, "SamplesPerPixel", 1) or 1)
    frames = list(pixels) if n_frames > 1 else [pixels]
    if samples == 1 and getattr(dataset, "PhotometricInterpretation", "MONOCHROME2") == "MONOCHROME1":
        # Minimum displayed white: invert over the stored range to the MONOCHROME2 convention.
        bits = int(getattr(dataset, "BitsStored", 8 * pixels.dtype.itemsize))
        signed = int(getattr(dataset, "PixelRepresentation", 0)) == 1
        low, high = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if signed else (0, (1 << bits) - 1)
        frames = [(low + high - frame.astype(np.int64)).astype(frame.dtype) for frame in frames]
    return frames


def _pillow_frames(path: Path) -> list[np.ndarray]:
    from PIL import Image, ImageSequence

    with Image.open(path) as image:
        return [np.array(page) for page in ImageSequence.Iterator(image)]


def _grey(path: Path, array: np.ndarray) -> np.ndarray:
    array = np.asarray(array)
    if array.ndim == 3 and array.shape[2] in (3, 4) and np.all(array[..., 0] == array[..., 1]) \
            and np.all(array[..., 1] == array[..., 2]):
        array = array[..., 0]  # grey stored as RGB(A)
    if array.ndim != 2:
        raise ValueError(f"{path}: expected a grey image, got shape {array.shape}")
    if array.dtype in (np.uint8, np.uint16):
        return array
    if array.dtype == bool:
        return array.astype(np.uint8)
    # Signed, 32-bit or float data: kept as float32 (no rescaling: see the module docstring).
    array = array.astype(np.float32)
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{path}: expected finite pixel values, got NaN or infinite ones")
    return array
