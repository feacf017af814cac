"""The robot agent's commands: ``vgm play``, ``vgm ros2-bag``; the Rerun options of every command that draws robots."""

from __future__ import annotations

import argparse
from pathlib import Path

from fleet import cli
from fleet.cli import add_command


def rerun_options(parser: argparse.ArgumentParser, default: str, *, always: bool = False) -> None:
    """``--rerun``, ``--rerun-to RRD``, ``--rerun-spawn`` (and with ``always``, ``--no-rerun``)."""
    parser.add_argument("--rerun", action="store_true",
                        help=f"write a Rerun recording to {default}; open it with: rerun RRD")
    parser.add_argument("--rerun-to", type=Path, default=None, metavar="RRD",
                        help="write the Rerun recording here instead (implies --rerun)")
    parser.add_argument("--rerun-spawn", action="store_true", help="also open a Rerun viewer on it (needs a display)")
    if always:
        parser.add_argument("--no-rerun", action="store_true", help="do not write the Rerun recording")


def recording(args: argparse.Namespace, logs: list[Path], *, default: Path, always: bool = False,
              **drawing) -> Path | None:
    """Writes the Rerun recording :func:`rerun_options` asked for, of ``logs``; the ``.rrd`` or None.

    ``drawing``: :func:`robot_agent.write_recording`'s ``db``, ``map_dir`` and ``replayed``.
    """
    wanted = args.rerun or args.rerun_to is not None or args.rerun_spawn or (always and not args.no_rerun)
    if not wanted:
        return None
    from robot_agent import write_recording

    return write_recording(logs, rrd=args.rerun_to or default, spawn=args.rerun_spawn, **drawing)


def write_csv(path: Path, trajectory) -> None:
    """``time_s,x,y,yaw`` rows, to the micro-unit (a person reads them; the log keeps full precision)."""
    import numpy as np

    np.savetxt(path, trajectory, delimiter=",", fmt="%.6f", header="time_s,x,y,yaw", comments="")


def cmd_play(args: argparse.Namespace) -> int:
    import json

    from robot_agent import default_rrd_path, describe_replay, replay, robot_ids

    # The log's own configuration unless -c names another (then the replay says where that departs).
    options = dict(use_run_config=args.config is None)
    config = cli.config(args)
    if args.relocalize:
        from fleet.client import LocalizationClient

        with LocalizationClient("replay", fleet=args.fleet, connect=tuple(args.connect or ["tcp/127.0.0.1:7447"]),
                                zenoh_config=args.zenoh) as client:
            result = replay(config, args.log, relocalize=client, **options)
    else:
        result = replay(config, args.log, **options)
    if args.out:
        write_csv(args.out, result["trajectory"])
    rrd = recording(args, [args.log], default=default_rrd_path(args.log), map_dir=args.map,
                    replayed={robot_ids([args.log])[0]: result["trajectory"]})
    if args.json:
        summary = {k: v for k, v in result.items() if k != "trajectory"}
        # The whole configuration is in the log (fleet.logs.read_metadata); its hash names it here.
        summary["metadata"] = {k: v for k, v in (result["metadata"] or {}).items() if k != "config"}
        print(json.dumps({**summary, "poses": len(result["trajectory"]), "rerun": rrd and str(rrd)}, indent=2))
        return 0
    print(f"{args.log}:")
    for line in describe_replay(result):
        print(f"  {line}")
    if rrd is not None:
        print(f"  rerun recording {rrd} (open with: rerun {rrd})")
    return 0


def ros2_namespace_of(robot_id: str) -> str:
    """A robot's default ROS 2 namespace (``robot-0`` -> ``/robot_0``), as ``vgm agent --source ros2`` names it."""
    from robot_agent._ros2 import namespace_of

    return namespace_of(robot_id)


def cmd_ros2_bag(args: argparse.Namespace) -> int:
    import os

    from fleet.ros2 import export_ros2_bag

    if not args.log.is_file():
        raise FileNotFoundError(f"no MCAP log at {args.log}")
    if args.out.resolve() == args.log.resolve():
        raise ValueError(f"the ROS 2 bag must be another file than the log {args.log}")
    # Written beside the bag first: a log without ROS 2 channels (or a failure) leaves no file behind.
    partial = args.out.with_name(args.out.name + ".partial")
    try:
        counts = export_ros2_bag(args.log, partial)
        if not counts:
            raise ValueError(f"{args.log} has no ROS 2 channels (they are written by vgm agent --source ros2 "
                             "or --ros2-log)")
        os.replace(partial, args.out)
    finally:
        partial.unlink(missing_ok=True)
    print(f"{args.out}: a ROS 2 bag of {sum(counts.values())} messages from {args.log}")
    for topic, count in sorted(counts.items()):
        print(f"  {topic}  {count}")
    return 0


def add_commands(commands: argparse._SubParsersAction) -> None:
    play = add_command(commands, "play", cmd_play, help="replay a robot's MCAP log through the EKF",
                       description="Replay a log's odometry and replies in their logged order; gives the logged "
                                   "fused track, or says where and why it departs.")
    play.add_argument("log", type=Path, help="MCAP log written by vgm agent or vgm demo")
    play.add_argument("--out", type=Path, default=None, help="write the trajectory as CSV")
    play.add_argument("--json", action="store_true", help="machine-readable summary")
    rerun_options(play, "the log's name with .rrd")
    play.add_argument("--map", type=Path, default=None,
                      help="the log's map, for the recording's occupancy grid and Fig. 6 (default: maps/<map_id> "
                           "here or beside the log's folder)")
    play.add_argument("--relocalize", action="store_true",
                      help="send the recorded requests to a live scheduler again and use its replies")
    cli.fleet_options(play)

    bag = add_command(commands, "ros2-bag", cmd_ros2_bag, help="write a log's ROS 2 channels as a ROS 2 bag",
                      description="Copy the ROS 2 channels of an agent's MCAP log (vgm agent --source ros2 or "
                                  "--ros2-log) to an MCAP file of their own, which ros2 bag and rosbags read (they "
                                  "refuse a file that also holds JSON channels); prints the topics and their counts.")
    bag.add_argument("log", type=Path, help="MCAP log written by vgm agent")
    bag.add_argument("--out", type=Path, required=True, metavar="BAG.mcap", help="the ROS 2 bag to write")
