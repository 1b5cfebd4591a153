"""``femtrack landmarks``: the clicking tool, driven by matplotlib events on the Agg backend (no display)."""

import numpy as np
import pytest
from matplotlib.backend_bases import KeyEvent, MouseEvent
from matplotlib.figure import Figure

from femtrack_core.pose_export import read_landmarks
from femtrack_core.ssm import default_model
from femtrack_core.tracker import FemurTracker
from femtrack_core.validation.simulate import simulate_sequence
from femtrack_ros.tools.landmarks_command import ClickSession, main

from _sequences import write_small_bag, uint8_images


@pytest.fixture(scope="module")
def model():
    return default_model()


@pytest.fixture(scope="module")
def sequence(model):
    return simulate_sequence(model, n_frames=1, image_size=(256, 256), pixel_spacing_mm=1.2, seed=3)


def _press(session, view, u, v):
    axes = session.axes[view]
    x, y = axes.transData.transform((u, v))
    session.figure.canvas.callbacks.process("button_press_event",
                                            MouseEvent("button_press_event", session.figure.canvas, x, y, button=1))


def _key(session, key):
    session.figure.canvas.callbacks.process("key_press_event",
                                            KeyEvent("key_press_event", session.figure.canvas, key=key))


def test_the_clicking_tool_writes_what_import_reads(model, sequence, tmp_path):
    images = uint8_images(sequence.frames[0])
    session = ClickSession(images, model.landmark_names, figure=Figure())
    names = model.landmark_names
    assert session.prompt.startswith(f"click {names[0]} in view a")
    for index in range(len(names)):
        _press(session, 1, 5.0, 5.0)  # the wrong view: ignored
        _press(session, 0, *sequence.landmarks_a[index])
        if index == 3:
            _key(session, "s")  # not visible in view b
        else:
            _press(session, 1, 1.0, 2.0)  # a mis-click, undone
            _key(session, "u")
            _press(session, 1, *sequence.landmarks_b[index])
    assert session.done and session.prompt.startswith("all landmarks asked")
    path = session.write(tmp_path / "clicks.yaml")
    a, b = read_landmarks(path, names)
    np.testing.assert_allclose(a, sequence.landmarks_a, atol=1e-6)
    np.testing.assert_allclose(np.delete(b, 3, axis=0), np.delete(sequence.landmarks_b, 3, axis=0), atol=1e-6)
    assert np.isnan(b[3]).all()
    # The tracker takes them: landmark 3 adds its ray.
    FemurTracker(model).initialise(sequence.frames[0].views, a, b)
    with pytest.raises(ValueError, match="no landmark was clicked"):
        ClickSession(images, names, figure=Figure()).write(tmp_path / "none.yaml")


def test_without_a_display_the_command_says_so(tmp_path, capsys):
    bag = write_small_bag(tmp_path / "bag", n_frames=1)
    assert main([str(bag), "-o", str(tmp_path / "clicks.yaml")]) == 1
    error = capsys.readouterr().err
    assert "no display" in error and not (tmp_path / "clicks.yaml").exists()
    assert main([str(tmp_path / "absent"), "-o", str(tmp_path / "clicks.yaml")]) == 1
