"""``femtrack import``: image folders + calibrations + landmarks to the node's input bag."""

import numpy as np
import pytest
from PIL import Image

from femtrack_core.calibration_formats import write_camcal, write_yaml
from femtrack_core.geometry import XRayView
from femtrack_core.pose_export import write_landmarks
from femtrack_core.ssm import default_model
from femtrack_ros import topics
from femtrack_ros.bag import BagReader
from femtrack_ros.tools.import_command import main

SIZE = (48, 32)  # width, height


def _views():
    return (XRayView.from_source_and_centre([0, -1000, 0], [0, 200, 0], [0, 0, 1], 2.0, SIZE),
            XRayView.from_source_and_centre([-1000, 0, 0], [200, 0, 0], [0, 0, 1], 2.0, SIZE))


def _inputs(tmp_path, n_frames=3, dtype=np.uint8, suffix=".png"):
    rng = np.random.default_rng(0)
    folders = []
    for name in ("a", "b"):
        folder = tmp_path / name
        folder.mkdir()
        for index in range(n_frames):
            pixels = rng.integers(0, np.iinfo(dtype).max, (SIZE[1], SIZE[0])).astype(dtype)
            Image.fromarray(pixels).save(folder / f"{index:03d}{suffix}")
        folders.append(folder)
    calibrations = [write_camcal(tmp_path / f"cal_{n}.txt", v) for n, v in zip("ab", _views())]
    names = default_model().landmark_names
    clicks = rng.uniform(0, 30, (2, len(names), 2))
    landmarks = write_landmarks(tmp_path / "clicks.csv", names, clicks[0], clicks[1])
    return folders, calibrations, landmarks


def _args(folders, calibrations, landmarks, output, *extra):
    return [str(folders[0]), str(folders[1]), "--calibration-a", str(calibrations[0]),
            "--calibration-b", str(calibrations[1]), "--landmarks", str(landmarks), "-o", str(output), *extra]


def test_import_writes_the_input_topics(tmp_path, capsys):
    folders, calibrations, landmarks = _inputs(tmp_path)
    output = tmp_path / "bag"
    assert main(_args(folders, calibrations, landmarks, output, "--frame-period", "0.04")) == 0
    reader = BagReader(output)
    available = reader.topics()
    for name in (topics.IMAGE_A, topics.IMAGE_B, topics.CALIBRATION_A, topics.CALIBRATION_B, topics.LANDMARKS):
        assert topics.resolve(name) in available
    assert topics.resolve(topics.GROUND_TRUTH_POSE) not in available
    stamps = [m.log_time_ns for m in reader.messages([topics.resolve(topics.IMAGE_A)])]
    assert len(stamps) == 3
    np.testing.assert_array_equal(np.diff(stamps), 40_000_000)
    assert "3 frame pairs" in capsys.readouterr().out


def test_import_16_bit_tiff_and_yaml_calibration(tmp_path):
    folders, _, landmarks = _inputs(tmp_path, n_frames=2, dtype=np.uint16, suffix=".tif")
    calibrations = [write_yaml(tmp_path / f"cal_{n}.yaml", v) for n, v in zip("ab", _views())]
    output = tmp_path / "bag"
    assert main(_args(folders, calibrations, landmarks, output, "--format", "yaml")) == 0
    assert len(list(BagReader(output).messages([topics.resolve(topics.IMAGE_B)]))) == 2


def _write_dicom(path, frames, photometric="MONOCHROME2", bits=16):
    from pydicom.dataset import FileDataset, FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid

    frames = np.asarray(frames, dtype=np.uint16)
    meta = FileMetaDataset()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    meta.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.12.1"
    meta.MediaStorageSOPInstanceUID = generate_uid()
    dataset = FileDataset(str(path), {}, file_meta=meta, preamble=b"\0" * 128)
    dataset.Rows, dataset.Columns = frames.shape[-2:]
    if frames.ndim == 3:
        dataset.NumberOfFrames = len(frames)
    dataset.SamplesPerPixel, dataset.PhotometricInterpretation = 1, photometric
    dataset.BitsAllocated, dataset.BitsStored, dataset.HighBit, dataset.PixelRepresentation = 16, bits, bits - 1, 0
    dataset.PixelData = frames.tobytes()
    dataset.save_as(path, enforce_file_format=True)


def _images(bag, topic):
    from femtrack_ros.conversions import image_to_array
    reader = BagReader(bag)
    return [image_to_array(reader.deserialize(m)) for m in reader.messages([topic])]


def test_import_dicom(tmp_path):
    pytest.importorskip("pydicom")
    folders, calibrations, landmarks = _inputs(tmp_path, n_frames=1)
    for folder in folders:
        for png in folder.glob("*.png"):
            _write_dicom(png.with_suffix(".dcm"), np.asarray(Image.open(png)).astype(np.uint16) * 200)
            png.unlink()
    output = tmp_path / "bag"
    assert main(_args(folders, calibrations, landmarks, output)) == 0
    assert len(list(BagReader(output).messages([topics.resolve(topics.IMAGE_A)]))) == 1


def test_monochrome1_dicom_is_inverted_to_the_monochrome2_convention(tmp_path):
    pytest.importorskip("pydicom")
    from femtrack_core.image_files import read_frames

    pixels = np.arange(SIZE[0] * SIZE[1], dtype=np.uint16).reshape(SIZE[1], SIZE[0]) * 3
    _write_dicom(tmp_path / "m1.dcm", pixels, "MONOCHROME1", bits=12)
    _write_dicom(tmp_path / "m2.dcm", 4095 - pixels, "MONOCHROME2", bits=12)
    (one,), (two,) = read_frames(tmp_path / "m1.dcm"), read_frames(tmp_path / "m2.dcm")
    np.testing.assert_array_equal(one, two)  # minimum displayed black in both


def test_a_multi_frame_dicom_is_a_sequence(tmp_path):
    pytest.importorskip("pydicom")
    rng = np.random.default_rng(1)
    cines = []
    for name in ("a", "b"):
        frames = rng.integers(0, 4000, (4, SIZE[1], SIZE[0])).astype(np.uint16)
        _write_dicom(tmp_path / f"cine_{name}.dcm", frames)
        cines.append(frames)
    _, calibrations, landmarks = _inputs(tmp_path, n_frames=1)
    output = tmp_path / "bag"
    assert main(_args([tmp_path / "cine_a.dcm", tmp_path / "cine_b.dcm"], calibrations, landmarks, output)) == 0
    images = _images(output, topics.resolve(topics.IMAGE_B))
    assert len(images) == 4
    for stored, written in zip(cines[1], images):
        np.testing.assert_array_equal(stored, written)


def test_files_are_taken_in_natural_order(tmp_path):
    from femtrack_core.image_files import image_files

    for name in ("10.png", "2.png", "1.png", "frame_11.png", "frame_9.png"):
        Image.fromarray(np.zeros((4, 4), np.uint8)).save(tmp_path / name)
    assert [p.name for p in image_files(tmp_path)] == ["1.png", "2.png", "10.png", "frame_9.png", "frame_11.png"]


def test_16_bit_grey_values_are_kept_as_stored(tmp_path):
    """No min/max rescaling: a hot pixel must not squash the content (the tracker windows robustly)."""
    from femtrack_core.image_files import read_frames

    pixels = (1000 + np.arange(SIZE[0] * SIZE[1]) % 2040).astype(np.uint16).reshape(SIZE[1], SIZE[0])
    pixels[3, 4] = 65535
    Image.fromarray(pixels).save(tmp_path / "hot.tif")
    (read,) = read_frames(tmp_path / "hot.tif")
    np.testing.assert_array_equal(read, pixels)


def test_import_without_clicks_writes_no_landmarks(tmp_path):
    folders, calibrations, _ = _inputs(tmp_path, n_frames=2)
    output = tmp_path / "bag"
    arguments = [str(folders[0]), str(folders[1]), "--calibration-a", str(calibrations[0]),
                 "--calibration-b", str(calibrations[1]), "-o", str(output)]
    assert main(arguments) == 0
    assert topics.resolve(topics.LANDMARKS) not in BagReader(output).topics()


@pytest.mark.parametrize("break_it, message", [
    ("count", "as many frames"),
    ("calibration", "cal_a.txt"),
    ("landmarks", "no landmark clicked"),
    ("size", "image size"),
])
def test_import_errors_are_one_line(tmp_path, capsys, break_it, message):
    folders, calibrations, landmarks = _inputs(tmp_path)
    if break_it == "count":
        next(folders[1].glob("*.png")).unlink()
    elif break_it == "calibration":
        calibrations[0].write_text("image size\n48,32\n")
    elif break_it == "landmarks":
        landmarks.write_text("name,view,u,v\n")
    elif break_it == "size":
        Image.fromarray(np.zeros((10, 10), np.uint8)).save(folders[0] / "001.png")
    assert main(_args(folders, calibrations, landmarks, tmp_path / "bag")) == 1
    error = capsys.readouterr().err
    assert message in error and error.count("\n") == 1 and "Traceback" not in error
