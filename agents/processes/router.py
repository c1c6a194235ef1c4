"""`lmid router`: a zenoh router, i.e. a zenoh session in router mode. lmid needs no other broker.

Every agent connects to it as a client. It listens on `--listen` (default tcp/127.0.0.1:7447);
`--config` takes a zenoh JSON5 file for TLS, credentials and access control.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import zenoh

from agents.common.parsing import Parser, seconds
from agents.common.runtime import DEFAULT_ENDPOINT, StopFlag, router_config
from protocol.errors import InputError


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="lmid router", description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help=f"endpoint to listen on (repeatable; default {DEFAULT_ENDPOINT})",
    )
    parser.add_argument("--config", type=Path, metavar="FILE", help="a zenoh JSON5 config file")
    parser.add_argument("--duration-s", type=seconds, help="stop after this many seconds")
    return parser


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    stop = StopFlag().install()
    listen = args.listen or [DEFAULT_ENDPOINT]
    try:
        session = zenoh.open(router_config(listen, args.config))
    except zenoh.ZError as exc:  # a port in use, an address not ours: the user's to fix
        reason = str(exc).splitlines()[0].split(" at /")[0]
        raise InputError(f"cannot listen on {', '.join(listen)}: {reason}") from None
    with session:
        print(f"lmid router: listening on {', '.join(listen)}", flush=True)
        stop.wait(args.duration_s)
    return 0
