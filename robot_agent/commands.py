"""The robot agent's commands: ``vgm play``; and the Rerun options of every command that draws robots."""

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
