"""``femtrack landmarks BAG -o clicks.yaml``: click the model's landmarks on the first frame of an input bag.

Shows the first image pair of the bag (view a left, view b right, read through
the robust intensity window of :mod:`femtrack_core.imaging`) and asks for the
model's landmarks in turn, each in view a and then in view b: a left click
places it, ``s`` skips it in that view (hidden there: a landmark seen in one
view adds its ray to the registration; at least 4 landmarks, 3 of them in both
views, are needed), ``u`` (or backspace) undoes the last step. When every
landmark has been asked for, the clicks are written as the YAML (or CSV, by the
suffix) that ``femtrack import --landmarks`` reads
(:func:`femtrack_core.pose_export.write_landmarks`), with the bag's first stamp
noted for the operator. :class:`ClickSession` holds the logic and its matplotlib
figure; it works without a display (Agg) when fed events, which is how it is tested.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from femtrack_core.imaging import IntensityWindow

VIEW_NAMES = ("view a", "view b")


class ClickSession:
    """The clicking of ``names`` on two images: a matplotlib figure and its event handlers.

    Parameters
    ----------
    images : ((H, W) array, (H, W) array)
        The first frame of view a and view b.
    names : sequence of str
        The model's landmark names, in the order asked.
    figure : matplotlib.figure.Figure, optional
        Where to draw (default: a new ``pyplot`` figure).

    Attributes
    ----------
    pixels : (2, L, 2) float
        Per view, the clicked ``(u, v)`` of each landmark (NaN: skipped or not yet asked).
    done : bool
        Every landmark has been asked for in both views.
    """

    def __init__(self, images, names, figure=None):
        import matplotlib.pyplot as plt

        self.names = list(names)
        if not self.names:
            raise ValueError("names: expected the model's landmark names, got none")
        self.pixels = np.full((2, len(self.names), 2), np.nan)
        self._steps = [(index, view) for index in range(len(self.names)) for view in (0, 1)]
        self._step = 0
        self.figure = figure if figure is not None else plt.figure(figsize=(12, 6))
        self.axes = self.figure.subplots(1, 2)
        self._markers = []
        for axes, image, title in zip(self.axes, images, VIEW_NAMES):
            display = IntensityWindow.from_image(np.asarray(image)).apply(image)
            axes.imshow(display, cmap="gray", interpolation="nearest")
            axes.set_title(title)
            axes.set_axis_off()
        self.figure.canvas.mpl_connect("button_press_event", self._on_click)
        self.figure.canvas.mpl_connect("key_press_event", self._on_key)
        self._show_prompt()

    @property
    def done(self) -> bool:
        return self._step >= len(self._steps)

    @property
    def prompt(self) -> str:
        """What the figure asks for now."""
        if self.done:
            return "all landmarks asked: close the window to write them (u: undo)"
        index, view = self._steps[self._step]
        return f"click {self.names[index]} in {VIEW_NAMES[view]} (s: not visible there, u: undo)"

    def click(self, view: int, u: float, v: float) -> bool:
        """A click at pixel ``(u, v)`` of ``view`` (0: a, 1: b); True if it placed the landmark asked for."""
        if self.done or view != self._steps[self._step][1]:
            return False
        index, _ = self._steps[self._step]
        self.pixels[view, index] = (u, v)
        self._markers.append(self.axes[view].plot([u], [v], "+", color="lime", markersize=12)[0])
        self._markers[-1].set_label(self.names[index])
        self.axes[view].annotate(self.names[index], (u, v), color="lime", fontsize=7)
        self._step += 1
        self._show_prompt()
        return True

    def skip(self) -> None:
        """The landmark asked for is not visible in that view."""
        if not self.done:
            self._markers.append(None)
            self._step += 1
            self._show_prompt()

    def undo(self) -> None:
        """Back one step (the last click or skip)."""
        if self._step == 0:
            return
        self._step -= 1
        index, view = self._steps[self._step]
        self.pixels[view, index] = np.nan
        marker = self._markers.pop()
        if marker is not None:
            marker.remove()
            self.axes[view].texts[-1].remove()
        self._show_prompt()

    def write(self, path) -> Path:
        """The clicks as ``femtrack import --landmarks`` reads them (YAML or CSV by the suffix)."""
        from femtrack_core.pose_export import write_landmarks

        if not np.isfinite(self.pixels[..., 0]).any():
            raise ValueError("no landmark was clicked: nothing to write")
        return write_landmarks(path, self.names, self.pixels[0], self.pixels[1])

    # ----------------------------------------------------------- events
    def _on_click(self, event) -> None:
        if event.button != 1 or event.xdata is None or event.inaxes not in tuple(self.axes):
            return
        self.click(list(self.axes).index(event.inaxes), float(event.xdata), float(event.ydata))

    def _on_key(self, event) -> None:
        if event.key == "s":
            self.skip()
        elif event.key in ("u", "backspace"):
            self.undo()

    def _show_prompt(self) -> None:
        self.figure.suptitle(self.prompt)
        self.figure.canvas.draw_idle()


def first_images(bag, namespace: str):
    """The first image of each view in ``bag`` (arrays) and its stamp (ns)."""
    from femtrack_ros import topics
    from femtrack_ros.bag import BagReader
    from femtrack_ros.conversions import image_to_array, stamp_to_ns

    reader = BagReader(bag)
    names = [topics.resolve(name, namespace) for name in (topics.IMAGE_A, topics.IMAGE_B)]
    found = {}
    for message in reader.messages(names):
        if message.topic not in found:
            found[message.topic] = reader.deserialize(message)
        if len(found) == 2:
            break
    missing = [name for name in names if name not in found]
    if missing:
        raise ValueError(f"{bag}: no image on {', '.join(missing)}")
    return (tuple(image_to_array(found[name]) for name in names), stamp_to_ns(found[names[0]].header.stamp))


def main(argv=None) -> int:
    from femtrack_ros import topics

    parser = argparse.ArgumentParser(prog="femtrack landmarks", description=__doc__.splitlines()[0])
    parser.add_argument("bag", help="input bag (e.g. written by femtrack import)")
    parser.add_argument("-o", "--output", required=True, help="clicks file to write (.yaml, .yml or .csv)")
    parser.add_argument("--model", default=None, help="shape model whose landmarks are clicked: .npz, or a mesh "
                                                       "with --model-landmarks (default: the embedded model)")
    parser.add_argument("--model-landmarks", default=None, help="for a mesh --model: YAML of its landmarks")
    parser.add_argument("--namespace", default=topics.DEFAULT_NAMESPACE, help="the bag's topic namespace")
    arguments = parser.parse_args(argv)
    import matplotlib
    import matplotlib.pyplot as plt

    from femtrack_core.ssm import default_model, load_model

    try:
        model = load_model(arguments.model, arguments.model_landmarks) if arguments.model else default_model()
        images, stamp = first_images(arguments.bag, arguments.namespace)
    except (ValueError, OSError) as error:
        print(f"femtrack landmarks: {error}", file=sys.stderr)
        return 1
    if matplotlib.get_backend().lower() == "agg":
        print("femtrack landmarks: no display (matplotlib backend Agg): run it where a window can open "
              "(set MPLBACKEND, e.g. TkAgg or QtAgg)", file=sys.stderr)
        return 1
    session = ClickSession(images, model.landmark_names)
    print(f"frame at stamp {stamp / 1e9:.3f} s: click each landmark in view a, then view b (s: not visible, "
          "u: undo); close the window when done")
    plt.show()
    try:
        path = session.write(arguments.output)
    except ValueError as error:
        print(f"femtrack landmarks: {error}", file=sys.stderr)
        return 1
    clicked = np.isfinite(session.pixels[..., 0])
    print(f"wrote {path}: {int(clicked.any(axis=0).sum())} landmarks ({int(clicked.all(axis=0).sum())} in both views)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
