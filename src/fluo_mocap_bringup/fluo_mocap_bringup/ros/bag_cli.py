"""``fluo bag play|record|info|recover``: MCAP bags from the command line.

Examples::

    fluo bag record -o runs/walk.mcap                       # every contract topic until Ctrl-C
    fluo bag record -o out.mcap /fluoro/image /sync/image --zstd --split-duration 60
    fluo bag info runs/walk.mcap [--json]                   # topics, types, counts, duration, size
    fluo bag play runs/walk.mcap --rate 2 --topics /fluoro/image /fluoro/exposure --clock
    fluo bag play runs/walk.mcap --start-paused             # then: ~/resume, ~/play_next (Trigger)
    fluo bag recover damaged.mcap -o fixed.mcap             # the intact chunks of a killed recording

Times are seconds of bag (log) time; ``--regex`` / ``--exclude`` are full-match regular expressions
as in rosbag2. ``play`` skips topics whose message type is not installed (with a warning) and plays
the others. ``record`` and ``play`` stop cleanly on Ctrl-C or SIGTERM.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from pathlib import Path

from fluo_mocap_bringup.bag.info import bag_info, format_info
from fluo_mocap_bringup.bag.reader import recover

__all__ = ["main"]


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="fluo bag", description=__doc__.split("\n\n")[0],
        epilog=__doc__.split("\n\n", 1)[1], formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = ap.add_subparsers(dest="verb", required=True, metavar="play|record|info|recover")

    p = sub.add_parser("play", help="publish a bag's messages with their recorded timing")
    p.add_argument("bag", help=".mcap file (or a folder of split files)")
    p.add_argument("--rate", type=float, default=1.0, help="speed factor (default 1.0)")
    p.add_argument("--loop", action="store_true", help="start again at the end")
    p.add_argument("--start-offset", type=float, default=0.0, metavar="S",
                   help="skip S seconds from the first message (default 0)")
    p.add_argument("--duration", type=float, default=0.0, metavar="S",
                   help="play S seconds of bag time (default 0 = to the end)")
    p.add_argument("--topics", nargs="+", default=[], metavar="TOPIC", help="only these topics")
    p.add_argument("--regex", default="", help="also topics that fully match this regular expression")
    p.add_argument("--exclude", default="", help="drop topics that fully match this regular expression")
    p.add_argument("--clock", nargs="?", type=float, const=40.0, default=None, metavar="HZ",
                   help="publish /clock with bag time (default 40 Hz when given)")
    p.add_argument("--start-paused", action="store_true", help="wait for ~/resume or ~/play_next")
    p.add_argument("--delay", type=float, default=0.0, metavar="S", help="wait S seconds before playing")
    p.add_argument("--wait-for-subscribers", type=float, default=2.0, metavar="S",
                   help="wait up to S seconds for a subscriber on every topic (default 2, 0 = no)")
    p.add_argument("--node-name", default="player")

    r = sub.add_parser("record", help="subscribe and write MCAP until Ctrl-C")
    r.add_argument("topics", nargs="*", help="topics (default: every contract topic except /clock)")
    r.add_argument("-o", "--output", default="", help="output .mcap (default recording_<date-time>.mcap)")
    r.add_argument("-a", "--all", action="store_true", help="also every other topic on the graph")
    r.add_argument("--zstd", action="store_true", help="zstd-compress chunks")
    r.add_argument("--split-size", type=float, default=0.0, metavar="MB", help="new file every MB (0 = off)")
    r.add_argument("--split-duration", type=float, default=0.0, metavar="S",
                   help="new file every S seconds (0 = off)")
    r.add_argument("--max-duration", type=float, default=0.0, metavar="S",
                   help="stop after S seconds of wall time (0 = until Ctrl-C)")
    r.add_argument("--json", action="store_true", help="print the summary as JSON")
    r.add_argument("--node-name", default="recorder")

    i = sub.add_parser("info", help="topics, types, counts, duration, size")
    i.add_argument("bag", nargs="+", help=".mcap file(s) or a folder of split files")
    i.add_argument("--json", action="store_true")

    c = sub.add_parser("recover", help="rewrite the intact chunks of a damaged file")
    c.add_argument("bag", help="the damaged .mcap")
    c.add_argument("-o", "--output", default="", help="output (default <stem>.recovered.mcap)")
    c.add_argument("--zstd", action="store_true")
    c.add_argument("--json", action="store_true")
    return ap


def _sigterm(signum, frame):
    raise KeyboardInterrupt


def _spin(node, until) -> None:
    """Spin ``node`` until ``until()`` is true or Ctrl-C / SIGTERM."""
    from rclpy.executors import ExternalShutdownException

    from fluo_common.ros.executors import make_executor

    executor = make_executor(node.context, node=node)
    executor.add_node(node)
    try:
        while node.context.ok() and not until():
            executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        executor.remove_node(node)


def _ros_node(factory, overrides: list):
    import rclpy
    from rclpy.parameter import Parameter

    signal.signal(signal.SIGTERM, _sigterm)
    rclpy.init(args=["fluo"])
    params = [Parameter(k, value=v) if not isinstance(v, list) else
              Parameter(k, Parameter.Type.STRING_ARRAY, v) for k, v in overrides]
    return rclpy, factory(parameter_overrides=params)


def _play(a) -> int:
    from fluo_mocap_bringup.ros.player import PlayerNode

    if not Path(a.bag).exists():
        raise FileNotFoundError(f"bag {a.bag} does not exist")
    overrides = [
        ("bag", a.bag), ("rate", float(a.rate)), ("loop", bool(a.loop)),
        ("start_offset_s", float(a.start_offset)), ("duration_s", float(a.duration)),
        ("regex", a.regex), ("exclude", a.exclude), ("clock", a.clock is not None),
        ("clock_hz", float(a.clock or 40.0)), ("start_paused", bool(a.start_paused)),
        ("delay_s", float(a.delay)), ("wait_for_subscribers_s", float(a.wait_for_subscribers)),
    ]
    if a.topics:
        overrides.append(("topics", list(a.topics)))
    rclpy, node = _ros_node(lambda **kw: PlayerNode(node_name=a.node_name, **kw), overrides)
    try:
        _spin(node, node.done.is_set)
        summary = node.close()
    finally:
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    print(json.dumps(summary, indent=2))
    return 0


def _record(a) -> int:
    from fluo_mocap_bringup.ros.recorder import RecorderNode

    overrides = [
        ("output", a.output), ("all", bool(a.all)), ("zstd", bool(a.zstd)),
        ("split_size_mb", float(a.split_size)), ("split_duration_s", float(a.split_duration)),
    ]
    if a.topics:
        overrides.append(("topics", list(a.topics)))
    rclpy, node = _ros_node(lambda **kw: RecorderNode(node_name=a.node_name, **kw), overrides)
    t_end = time.monotonic() + a.max_duration if a.max_duration > 0 else None
    try:
        _spin(node, lambda: t_end is not None and time.monotonic() >= t_end)
    finally:
        summary = node.close()
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    if a.json:
        print(json.dumps(summary, indent=2))
    else:
        print(f"wrote {', '.join(summary['files'])}: {summary['messages']} messages, "
              f"{summary['bytes']} bytes, {summary['dropped_total']} dropped")
        for t, n in sorted(summary["topics"].items()):
            print(f"  {t}: {n}")
        for t, why in summary["skipped_topics"].items():
            print(f"  skipped {t}: {why}")
    return 0


def _info(a) -> int:
    info = bag_info(a.bag if len(a.bag) > 1 else a.bag[0])
    print(json.dumps(info.as_dict(), indent=2) if a.json else format_info(info))
    return 0


def _recover(a) -> int:
    src = Path(a.bag)
    if not src.is_file():
        raise FileNotFoundError(f"bag {src} does not exist")
    dst = Path(a.output) if a.output else src.with_name(f"{src.stem}.recovered.mcap")
    res = recover(src, dst, zstd=a.zstd)
    if a.json:
        print(json.dumps(res, indent=2))
    else:
        state = "was complete" if res["complete"] else f"was cut at byte {res['truncated_at']}"
        print(f"{src} {state}: {res['chunks_ok']} intact chunks, {res['chunks_bad']} bad; "
              f"wrote {res['messages']} messages to {dst}")
        for p in res["problems"]:
            print(f"  {p}")
    return 0


def main(argv: list[str] | None = None) -> int:
    a = _parser().parse_args(sys.argv[1:] if argv is None else argv)
    return {"play": _play, "record": _record, "info": _info, "recover": _recover}[a.verb](a)


if __name__ == "__main__":
    sys.exit(main())
