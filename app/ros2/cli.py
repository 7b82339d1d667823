"""`expertpid ros2` (the node) and `expertpid export` (a ROS 2 parameter file), added to the
command line by `add_parsers`. Every user error is one message and exit status 2; without the
`ros` extra, `expertpid ros2` says which extra to install."""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from typing import Any

from app.ros2 import EXTRA_HINT
from app.ros2.params import NODE_NAME, PARAMS

ROS_ARGS = "--ros-args"
TOKEN_ENV = "EXPERTPID_INSTRUCTOR_TOKEN"


def split_ros_args(argv: Sequence[str]) -> tuple[list[str], list[str]]:
    """The command line before `--ros-args`, and `--ros-args ...` (rclpy's) from there."""
    argv = list(argv)
    if ROS_ARGS not in argv:
        return argv, []
    i = argv.index(ROS_ARGS)
    return argv[:i], argv[i:]


def _params_epilog() -> str:
    lines = [f"ROS parameters of {NODE_NAME} (--ros-args -p NAME:=VALUE, or --params-file):"]
    for p in PARAMS:
        default = json.dumps(p.default) if not isinstance(p.default, str) else repr(p.default)
        lines.append(f"  {p.name} = {default}: {p.description}")
    return "\n".join(lines)


def add_parsers(sub: Any, whole: Any) -> None:
    ros2 = sub.add_parser(
        "ros2",
        help="run a knowledge base on a real UGV: the ROS 2 node expertpid_tracker",
        description="Subscribe to the UAV's and the UGV's poses and publish velocity commands "
        "computed by the lab's own expert controller. Everything after --ros-args goes to ROS "
        "(parameters, remappings, --params-file). See docs/ros2.md.",
        epilog=_params_epilog(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    g = ros2.add_argument_group("knowledge base (default: Table 1, or the parameter kb_json)")
    g.add_argument("--kb", metavar="FILE.json", help="a knowledge-base file")
    g.add_argument("--server", metavar="URL", help="a lab server (expertpid serve) to read from")
    g.add_argument("--kb-id", metavar="ID", help="the knowledge base's id in the server's library")
    g.add_argument("--version", type=whole(1), metavar="N", help="that version (default: current)")
    g.add_argument(
        "--token",
        metavar="TOKEN",
        help=f"the instructor's token, if the server wants one (or {TOKEN_ENV})",
    )
    g.add_argument(
        "--follow",
        action="store_true",
        help="take each version newly saved in the library (within a second)",
    )
    ros2.add_argument(
        "--uav",
        metavar="mavlink:CONNECTION",
        help="the UAV's position from MAVLink (e.g. mavlink:udpin:0.0.0.0:14550)",
    )
    ros2.add_argument(
        "--record",
        metavar="FILE.mcap",
        help="write a ROS 2 bag of the poses, the commands and the state",
    )
    ros2.set_defaults(handler=run_ros2)

    export = sub.add_parser(
        "export",
        help="write a knowledge base as a ROS 2 parameter file for expertpid ros2",
        description="The file lists every parameter of expertpid_tracker, the knowledge base "
        "in kb_json: `expertpid ros2 --ros-args --params-file FILE` runs it.",
    )
    export.add_argument(
        "--kb",
        required=True,
        metavar="ID|FILE.json",
        help="a library id (with --server, or --db) or a file",
    )
    export.add_argument(
        "--format",
        choices=("ros2-params",),
        default="ros2-params",
        help="ros2-params: a ROS 2 parameter file (YAML)",
    )
    export.add_argument("--server", metavar="URL", help="read the library of this lab server")
    export.add_argument("--db", metavar="URL", help="read this library database (as serve)")
    export.add_argument(
        "--version", type=whole(1), metavar="N", help="that version (default: current)"
    )
    export.add_argument("--token", metavar="TOKEN", help=f"the instructor's token (or {TOKEN_ENV})")
    export.add_argument("-o", "--out", metavar="FILE", help="write here (default: stdout)")
    export.set_defaults(handler=run_export)  # fmt: skip


def _error(message: str) -> Exception:
    from app.flags import CliError

    return CliError(message)


def _require_ros(mavlink: bool) -> None:
    missing = []
    for name in ("rclpy", "geometry_msgs.msg", "nav_msgs.msg", "diagnostic_msgs.msg"):
        try:
            __import__(name)
        except ImportError:
            missing.append(name.split(".")[0])
    if mavlink:
        try:
            __import__("pymavlink.mavutil")
        except ImportError:
            missing.append("pymavlink")
    if missing:
        raise _error(f"expertpid ros2: {EXTRA_HINT} (missing: {', '.join(missing)})")


def _knowledge(args: argparse.Namespace) -> tuple[Any, Any]:
    """The knowledge base the command line names (None: the node's parameters say), and the
    client --follow polls."""
    from app.ros2.library import LibraryClient, LibraryError, from_file

    token = args.token or os.environ.get(TOKEN_ENV) or None
    if args.kb and (args.server or args.kb_id):
        raise _error("--kb: give either a file (--kb) or a library (--server URL --kb-id ID)")
    if args.server and not args.kb_id:
        raise _error("--server: name the knowledge base with --kb-id ID")
    if args.kb_id and not args.server:
        raise _error("--kb-id: give the lab server with --server URL")
    if args.version is not None and not args.kb_id:
        raise _error("--version: a version of a library knowledge base (--server, --kb-id)")
    if args.follow and not args.kb_id:
        raise _error("--follow: follows a library knowledge base (--server URL --kb-id ID)")
    if args.follow and args.version is not None:
        raise _error("--follow: takes each new version; it does not go with --version")
    try:
        if args.kb:
            return from_file(args.kb), None
        if args.kb_id:
            client = LibraryClient(args.server, token)
            got = client.get(args.kb_id, args.version)
            return got, client if args.follow else None
    except LibraryError as exc:
        raise _error(str(exc)) from None
    return None, None


def run_ros2(args: argparse.Namespace) -> int:
    _require_ros(bool(args.uav) or any("uav:=" in a for a in args.ros_args))
    knowledge, follow = _knowledge(args)
    from app.ros2.node import Inputs, run

    return run(Inputs(args.ros_args, knowledge, follow, args.uav, args.record))


def _export_source(args: argparse.Namespace) -> Any:
    from app.ros2.library import LibraryClient, LibraryError, from_file

    is_file = args.kb.lower().endswith(".json") or os.path.sep in args.kb
    try:
        if is_file or (os.path.lexists(args.kb) and not args.server and not args.db):
            if args.server or args.db or args.version is not None:
                raise _error("--kb: a file is exported as it is (no --server, --db or --version)")
            return from_file(args.kb)
        if args.server:
            if args.db:
                raise _error("--server: read a server's library or a database (--db), not both")
            token = args.token or os.environ.get(TOKEN_ENV) or None
            return LibraryClient(args.server, token).get(args.kb, args.version)
    except LibraryError as exc:
        raise _error(str(exc)) from None
    return _from_database(args)


def _from_database(args: argparse.Namespace) -> Any:
    from app.ros2.library import Knowledge
    from app.settings import Settings
    from kb.store import KnowledgeBaseStore, NotFound, StoreError

    url = args.db or Settings().database_url()
    store = None
    try:
        store = KnowledgeBaseStore(url)
        store.migrate()
        if args.version is None:
            got = store.get(args.kb)
            doc, n = got.document, got.version
        else:
            v = store.version(args.kb, args.version)
            if v.document is None:
                raise _error(f"--version: version {args.version} of {args.kb} is a deletion")
            doc, n = v.document, args.version
    except NotFound as exc:
        raise _error(f"--kb: {exc} ({url})") from None
    except (StoreError, ValueError) as exc:
        raise _error(f"--db: {exc}") from None
    finally:
        if store is not None:
            store.close()
    return Knowledge(doc, f"{args.kb} version {n}", args.kb, n)


def run_export(args: argparse.Namespace) -> int:
    from app.ros2.params import params_file
    from kb.document import dump_document

    k = _export_source(args)
    text = params_file({"kb_json": dump_document(k.document), "kb_label": k.label})
    if not args.out:
        sys.stdout.write(text)
        return 0
    try:
        with open(args.out, "w", encoding="utf-8") as f:
            f.write(text)
    except OSError as exc:
        raise _error(f"--out: cannot write {args.out}: {exc.strerror}") from None
    print(f"wrote {args.out}: {k.label} ({NODE_NAME}: --ros-args --params-file {args.out})",
          file=sys.stderr)  # fmt: skip
    return 0
