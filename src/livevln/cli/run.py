"""``livevln run``: the robot client, a robot driven in real time against a navigator server
(the work: ``cli.deploy``)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from livevln.cli.options import (
    FIELD_ROBOTS,
    _domain_id,
    _format_option,
    _motion_options,
    _positive,
    _quiet_option,
    _runtime_list,
    _runtimes_epilog,
    _seconds,
    _server_url,
    _time_scale,
    _token,
    _token_options,
)
from livevln.core.errors import ConfigError

ROBOTS_EPILOG = """real robots:
  http           GET /frame (JPEG), GET /pose, POST /forward {distance_m}, /rotate
                 {angle_deg}, /stop, each answering when done (docs/deployment.md)
  velocity-http  POST /cmd_vel {v, omega} streamed at the profile's control rate, GET /odom,
                 GET /frame (pose and camera JPEG), POST /stop; the base's watchdog stops it
                 when commands stop
  ros2           geometry_msgs/Twist on cmd_vel, nav_msgs/Odometry on odom,
                 sensor_msgs/CompressedImage, as a ROS 2 node (rclpy) or over Cyclone DDS
                 (docs/ros2.md)

example (two machines):
  gpu$   livevln serve --host 0.0.0.0 --token SECRET --navigator hf-qwen-vl --model DIR
  robot$ livevln run --server ws://gpu:8765 --token SECRET --robot http \\
           --robot-url http://127.0.0.1:8080 --instruction "walk to the kitchen and stop"
"""


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """``run``'s options."""
    run = sub.add_parser(
        "run",
        help="the robot client: drive a robot in real time against a navigator server",
        description=(
            "Drive a robot in real time with a runtime, against `livevln serve` (or a proxy to "
            "a navigator's own server).\n\n"
            "A real robot (--robot http, velocity-http or ros2) follows --instruction (or the\n"
            "instructions of --instructions FILE): no world is built, nothing of the simulator\n"
            "is imported, and the figures are continuity metrics (waiting, pauses, episode\n"
            "time) and the trajectory from odometry; there are no task metrics, since nothing\n"
            "knows the goal. The simulated robot (--robot sim, needs the [sim] extra) runs the\n"
            "episodes of --split in the embedded world and adds SR, SPL, nDTW.\n\n"
            "Writes a JSONL event log per episode, the bench-schema JSON and tables into --out; "
            "`livevln report` reads them. Exits 0 when every episode ended, 1 when one ended in "
            "error (a robot fault, the server lost for good; the robot halted first, the "
            "reason printed and logged), 2 on a bad option or an unreachable server, 130 on "
            "Ctrl-C (robot halted first)."
        ),
        epilog=_runtimes_epilog() + "\n\n" + ROBOTS_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    run.add_argument("--server", required=True, type=_server_url,
                     help="ws://host:port (wss:// for TLS) of `livevln serve`, or a proxy to an "
                          "existing server: streamvln+http://host:5801 (StreamVLN's /eval_vln) "
                          "or livevln-demo+http://host:5802 (the LiveVLN demo's /get_action); "
                          "proxies run in skip mode. navida+openai://host:8000/v1 "
                          "(navida+openai+https:// for TLS): a NaVIDA-style model served by "
                          "vLLM or any OpenAI-compatible chat-completions server, frames sent "
                          "as images, the committed prefix continued by the server "
                          "(continue_final_message); the query may set model=NAME (default: "
                          "the one model GET /v1/models lists), prefix=skip (skip mode, for "
                          "servers without continue_final_message), history=N (earlier "
                          "frames sent, default 8), max_tokens=N (default 32), "
                          "template=FILE (the prompt: $instruction, $history, $round, "
                          "$pending, $grammar), grammar=NAME (streamvln, navida, uninavid, "
                          "navila, navid; default navida) and vLLM's sampling parameters "
                          "(temperature=0.2, top_p, seed, stop, top_k, min_p, ...; default "
                          "greedy; docs/navigators.md); the token below is its API key, sent "
                          "as a Bearer token")
    run.add_argument("--robot", choices=("sim", *FIELD_ROBOTS), default="sim",
                     help="sim: the embedded MuJoCo robot; http: a unit-level motion API; "
                          "velocity-http: the HTTP velocity API; ros2: ROS 2 cmd_vel/odom over "
                          "DDS (see below) (default: sim)")
    run.add_argument("--robot-url", default="",
                     help="base URL of the robot's HTTP API (--robot http, velocity-http)")
    ros2 = run.add_argument_group("ROS 2 (--robot ros2; docs/ros2.md)")
    ros2.add_argument("--ros2-backend", choices=("rclpy", "dds"), default=None,
                      help="rclpy: a ROS 2 node (ROS 2's rclpy, e.g. Jazzy's PyPI wheels: "
                           "the [ros2] extra), on the middleware it loads (RMW_IMPLEMENTATION); "
                           "dds: Cyclone DDS's bindings (the [robot] extra), no ROS install "
                           "(default: rclpy when it imports, else dds)")
    ros2.add_argument("--ros2-domain", type=_domain_id, default=None, metavar="ID",
                      help="DDS domain id (default: $ROS_DOMAIN_ID, else 0); the network "
                           "interface comes from $CYCLONEDDS_URI (dds) or the middleware's "
                           "settings (rclpy: ROS_AUTOMATIC_DISCOVERY_RANGE, ...)")
    ros2.add_argument("--ros2-use-sim-time", action="store_true",
                      help="rclpy: set the node's use_sim_time parameter (its clock, which "
                           "stamps --ros2-stamped commands, follows /clock)")
    ros2.add_argument("--ros2-cmd-vel", default="cmd_vel", metavar="TOPIC",
                      help="velocity command topic, geometry_msgs/Twist (default: cmd_vel)")
    ros2.add_argument("--ros2-stamped", action="store_true",
                      help="publish geometry_msgs/TwistStamped instead, stamped with this "
                           "computer's clock (rclpy: the node's, /clock with "
                           "--ros2-use-sim-time): what diff_drive_controller reads on ~/cmd_vel "
                           "(Humble and Iron by default, use_stamped_vel: true; Jazzy always); "
                           "plain Twist only with use_stamped_vel: false, on "
                           "~/cmd_vel_unstamped")
    ros2.add_argument("--ros2-odom", default="odom", metavar="TOPIC",
                      help="odometry topic, nav_msgs/Odometry (default: odom)")
    ros2.add_argument("--ros2-image", default="camera/image_raw/compressed", metavar="TOPIC",
                      help="camera topic, sensor_msgs/CompressedImage (JPEG); '' for none "
                           "(default: camera/image_raw/compressed)")
    run.add_argument("--instruction", action="append", default=None, metavar="TEXT",
                     help="a real robot's instruction; repeat for several episodes")
    run.add_argument("--instructions", type=Path, default=None, metavar="FILE",
                     help="a real robot's instructions: one per line, or a VLN-CE .json(.gz) "
                          "whose instruction texts are used")
    run.add_argument("--runtimes", "--runtime", dest="runtimes", type=_runtime_list,
                     default=("livevln",), help="runtime(s), comma-separated (default: livevln)")
    run.add_argument("--profile", default="navida-g1",
                     help="the navigator's grammar, the sensing time the guard budgets for and "
                          "the robot's [motion] limits (default: navida-g1)")
    run.add_argument("--split", default="val_unseen",
                     help="--robot sim: shipped split or a VLN-CE .json.gz file "
                          "(default: val_unseen)")
    run.add_argument("--episodes", type=_positive, default=3,
                     help="--robot sim: the first N episodes of the split (default: 3)")
    run.add_argument("--seed", type=int, default=0, help="noise and timing seed (default: 0)")
    run.add_argument("--time-scale", type=_time_scale, default=1.0,
                     help="wall seconds per profile second: below 1 runs faster than real "
                          "time, for simulated robots and tests; at most 100 (default: 1, real "
                          "speed); a `livevln serve --profile` at another scale is refused")
    run.add_argument("--reconnect-s", type=_seconds, default=30.0, metavar="S",
                     help="ws:// and wss://: a lost server is waited for this long, the robot "
                          "halted and its rounds late, not failed (a server restarting, its "
                          "model reloading); past it the episode ends in error (default: 30)")
    _token_options(run, "the token the server requires, if any (navida+openai: the API key, "
                        "sent as 'Authorization: Bearer')")
    run.add_argument("--ca", type=Path, default=None, metavar="PEM",
                     help="wss:// only: verify the server against this CA bundle (a "
                          "self-signed server's own certificate) instead of the system's "
                          "trust store")
    run.add_argument("--step-limit", type=_positive, default=500,
                     help="primitive steps after which an episode is ended (default: 500)")
    _format_option(run)
    _quiet_option(run)
    run.add_argument("--out", type=Path, default=Path("runs/run"),
                     help="run folder: JSON, tables and logs/ (default: runs/run)")
    run.add_argument("--record-mcap", type=Path, default=None, metavar="FILE",
                     help="also record every episode into this MCAP file, on the wall clock "
                          "(Foxglove; the [mcap] extra): rounds and units as timeline "
                          "events, every sensed pose and camera frame (--robot sim: rendered "
                          "where the robot was when the navigator takes none), a velocity "
                          "robot's odometry, speeds and commands (channels: `livevln export "
                          "--help`)")
    _motion_options(run, "a velocity robot crosses committed units at speed (needs a profile "
                         "with [motion]; --robot sim, velocity-http or ros2)")


def dispatch(args: argparse.Namespace, command: str) -> int:
    """``livevln run``: a real robot follows instructions; the simulated one runs episodes."""
    from livevln.cli import deploy

    given = bool(args.instruction or args.instructions)
    if args.record_mcap is not None:
        from livevln.cli.export import check_mcap

        check_mcap(args.record_mcap, "--record-mcap", "livevln run --record-mcap")
    if args.robot == "sim":
        if given:
            raise ConfigError("--instruction and --instructions are for real robots (--robot "
                              "http, velocity-http or ros2): the simulated robot runs the "
                              "episodes of --split")
        return deploy.run(args.server, args.runtimes, args.profile, args.split, args.episodes,
                          args.seed, args.time_scale, _token(args), args.out, command,
                          step_limit=args.step_limit, motion=args.motion, fmt=args.fmt,
                          quiet=args.quiet, ca=args.ca, reconnect_s=args.reconnect_s,
                          record_mcap=args.record_mcap)
    from livevln.deploy.field import load_instructions

    instructions = tuple(args.instruction or ())
    if args.instructions is not None:
        instructions += load_instructions(args.instructions)
    ros2: dict[str, Any] = {"cmd_vel_topic": args.ros2_cmd_vel, "odom_topic": args.ros2_odom,
                            "image_topic": args.ros2_image, "cmd_vel_stamped": args.ros2_stamped}
    if args.ros2_domain is not None:
        ros2["domain_id"] = args.ros2_domain
    if args.ros2_backend is not None:
        ros2["backend"] = args.ros2_backend
    if args.ros2_use_sim_time:
        ros2["use_sim_time"] = True
    return deploy.run_field(args.server, args.runtimes, args.profile, instructions,
                            args.robot, args.robot_url, ros2, args.seed, args.time_scale,
                            _token(args), args.out, command, args.step_limit, args.motion,
                            fmt=args.fmt, quiet=args.quiet, ca=args.ca,
                            reconnect_s=args.reconnect_s, record_mcap=args.record_mcap)
