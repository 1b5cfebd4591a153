"""``femtrack``: one command for the node, the offline tracker, bags, topics and the demo.

``femtrack <command> [arguments]``; ``femtrack <command> --help`` for each.
Commands load lazily so that ``femtrack --help`` starts quickly.
"""

from __future__ import annotations

import importlib
import sys

#: command -> (module with ``main(argv) -> int``, one-line help)
COMMANDS = {
    "node": ("femtrack_ros.node", "run the tracking node (lifecycle; ROS arguments after --ros-args)"),
    "track": ("femtrack_ros.tools.track_command", "track a bag offline (no DDS) into an output bag"),
    "bag": ("femtrack_ros.tools.bag_commands", "record, play, inspect or repair MCAP bags (rosbag2 layout)"),
    "topic": ("femtrack_ros.tools.topic_commands", "list, inspect, echo and time live topics"),
    "import": ("femtrack_ros.tools.import_command", "image folders + calibrations + landmarks to an input bag"),
    "landmarks": ("femtrack_ros.tools.landmarks_command", "click the model's landmarks on a bag's first frame"),
    "demo": ("femtrack_ros.benchmarks.demo", "replay the demo bag through the live node and print the pose errors"),
}


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: femtrack <command> [arguments]\n\ncommands:")
        for name, (_, text) in COMMANDS.items():
            print(f"  {name:<8} {text}")
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"femtrack: unknown command {name!r}; expected one of {', '.join(COMMANDS)}", file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    if name == "node":
        # rclpy parses its own --ros-args; the program name must come first.
        return module.main(["femtrack node", *rest])
    return module.main(rest)


if __name__ == "__main__":
    sys.exit(main())
