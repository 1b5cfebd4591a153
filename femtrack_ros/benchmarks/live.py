"""Live benchmark (issue 15): a 1024^2 femur sequence at 30 Hz into the node over DDS (loopback).

``python -m femtrack_ros.benchmarks.live [--seconds 180] [--output DIR] [-p NAME:=VALUE]
[--image-publisher-profile XML]``
(``make benchmark-live``, ``LIVE_ARGS="--seconds 60"``) is the soak
(:func:`femtrack_ros.benchmarks.soak.run_soak`) as a live session sees it: the
node in a process of its own with its default parameters (``queue_policy:
latest``), this process publishing the default SSM's silhouettes of a femur
flexing 1 deg per frame (``--frames`` frames, forwards and backwards) at
1024 x 1024 px and ``--rate`` Hz, with the landmark clicks, and listening to the
states and diagnostics. It prints one line::

    live: offered N pairs at 30.0 Hz, states S, tracked K (P %), latency p50/p95/p99 X/Y/Z ms, DDS drops D, never paired U

and writes ``live.json`` (every count, the latencies' percentiles, the node's
memory, the load average and CPU probe before and after, the targets, the code revision) to
``--output``.

* offered: pairs published; states: ``/femtrack/state`` messages received
  (count in = count out when S = N - U); tracked: states with a pose (OK or
  INITIALISING);
* latency: end to end, pair published to its state received (one monotonic
  clock), over the frames the tracker worked on: the skipped ones (answered
  at once, LOST "skipped: tracker busy") are not in it;
* DDS drops: images the node never received (gaps in the publication sequence
  numbers, both views); never paired: pairs the node never formed.

Targets (issue 15): >= 90 % tracked, p99 <= 100 ms, count in = count out, node
RSS < 1 GiB. The machine's load (other processes on the same cores) changes
the result: the JSON records the load average beside it. So does the images'
publisher: ``--image-publisher-profile femtrack_ros/fastdds_image_publisher.xml``
gives this process (standing in for the rig's publisher) the shipped Fast DDS
profile, a 50 ms heartbeat, the node keeping Fast DDS's defaults.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from femtrack_ros.benchmarks.provenance import cpu_probe_ms, revision
from femtrack_ros.benchmarks.soak import percentiles, run_soak

TARGETS = {"tracked_fraction": 0.90, "p99_ms": 100.0, "rss_mib": 1024.0}
DEFAULT_OUTPUT = Path("out") / "benchmark"


def line(result, rate_hz: float) -> str:
    """The one-line summary (see the module docstring)."""
    p50, p95, p99 = (value * 1e3 for value in percentiles(result.processed_latencies))
    share = 100.0 * result.tracked / result.frames_in if result.frames_in else float("nan")
    drops = sum(result.dds_lost)
    return (f"live: offered {result.frames_in} pairs at {rate_hz:.1f} Hz, states {result.frames_out}, tracked "
            f"{result.tracked} ({share:.1f} %), latency p50/p95/p99 {p50:.0f}/{p95:.0f}/{p99:.0f} ms, "
            f"DDS drops {drops}, never paired {result.never_paired}")


def report(result, *, rate_hz: float, arguments: dict, load_before, load_after, probe_ms=(None, None)) -> dict:
    """Everything the run measured, with the targets and whether they were met.

    ``probe_ms``: :func:`~femtrack_ros.benchmarks.provenance.cpu_probe_ms` before and after the run.
    """
    p99_ms = percentiles(result.processed_latencies)[2] * 1e3
    tracked_fraction = result.tracked / result.frames_in if result.frames_in else 0.0
    rss_max_mib = None if result.rss_max_kib is None else result.rss_max_kib / 1024
    count_in_out = result.never_paired is not None and result.frames_out == result.frames_in - result.never_paired

    def ms(values):
        return dict(zip(("p50", "p95", "p99"), (round(v * 1e3, 2) for v in percentiles(values))))

    return {
        "line": line(result, rate_hz), "arguments": arguments, "duration_s": round(result.duration_s, 2),
        "offered": result.frames_in, "states": result.frames_out, "tracked": result.tracked,
        "statuses": result.statuses, "skipped": result.skipped, "refused": result.refused,
        "lost_reasons": dict(sorted(result.lost_reasons.items(), key=lambda item: -item[1])[:5]),
        "dds_lost_images": list(result.dds_lost), "never_paired": result.never_paired,
        "images_not_paired": list(result.not_paired), "frames_answered_once": result.frames_answered_once,
        "latency_ms": {"processed_end_to_end": ms(result.processed_latencies),
                       "all_states_end_to_end": ms(result.end_to_end_latencies),
                       "node_reported": ms(result.node_latencies)},
        "node_rss_mib": {"start": _mib(result.rss_start_kib), "max": _mib(result.rss_max_kib),
                         "end": _mib(result.rss_end_kib)},
        "load_average_1_5_15": {"before": list(load_before), "after": list(load_after)},
        "cpu_probe_ms": {"before": _round2(probe_ms[0]), "after": _round2(probe_ms[1])},
        "cpu_s": {"node": _round(result.node_cpu_s), "publisher_and_listener": _round(result.publisher_cpu_s)},
        "cpus": os.cpu_count(),
        "targets": TARGETS,
        "met": {"tracked": tracked_fraction >= TARGETS["tracked_fraction"], "p99": p99_ms <= TARGETS["p99_ms"],
                "count_in_equals_count_out": count_in_out,
                "rss": rss_max_mib is not None and rss_max_mib < TARGETS["rss_mib"]},
    }


def _round(value):
    return None if value is None else round(value, 1)


def _round2(value):
    return None if value is None else round(value, 2)


def _mib(kib):
    return None if kib is None else round(kib / 1024, 1)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m femtrack_ros.benchmarks.live", description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=180.0, help="how long to publish (default 180)")
    parser.add_argument("--rate", type=float, default=30.0, help="image pairs per second (default 30)")
    parser.add_argument("--frames", type=int, default=30, help="frames of the sequence, 1 deg apart (default 30)")
    parser.add_argument("--image-size", type=int, default=1024, metavar="PX", help="detector side (default 1024)")
    parser.add_argument("-p", "--param", action="append", default=[], metavar="NAME:=VALUE",
                        help="node parameter (repeatable), e.g. queue_policy:=all")
    parser.add_argument("--image-publisher-profile", type=Path, default=None, metavar="XML",
                        help="Fast DDS profile of the images' publisher only (e.g. femtrack_ros/"
                             "fastdds_image_publisher.xml; default: Fast DDS's defaults)")
    parser.add_argument("--output", type=Path, default=DEFAULT_OUTPUT, help=f"folder of live.json ({DEFAULT_OUTPUT})")
    arguments = parser.parse_args(argv)
    if arguments.seconds <= 0 or arguments.rate <= 0 or arguments.frames < 2 or arguments.image_size < 64:
        print("live: --seconds and --rate must be > 0, --frames >= 2, --image-size >= 64", file=sys.stderr)
        return 2
    load_before, probe_before = os.getloadavg(), cpu_probe_ms()
    try:
        result = run_soak(arguments.seconds, rate_hz=arguments.rate, n_frames=arguments.frames, flexion_step_deg=1.0,
                          image_size=(arguments.image_size,) * 2, drain_s=60.0, node_parameters=arguments.param,
                          image_publisher_profile=arguments.image_publisher_profile)
    except (RuntimeError, ValueError) as error:
        print(f"live: {error}", file=sys.stderr)
        return 1
    summary = report(result, rate_hz=arguments.rate, load_before=load_before, load_after=os.getloadavg(),
                     probe_ms=(probe_before, cpu_probe_ms()),
                     arguments={name: str(value) if isinstance(value, Path) else value
                                for name, value in vars(arguments).items()})
    summary["revision"] = revision()
    arguments.output.mkdir(parents=True, exist_ok=True)
    (arguments.output / "live.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    print(summary["line"], flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
