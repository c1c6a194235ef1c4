"""`lmid replay FILE.mcap [--speed X] [--robots ...] [--kinds ...] [--linger-s S]`: publishes a recording again.

Messages go out on their keys in the order and at the pace they were recorded, `--speed` times
faster (`--speed inf`: as fast as the bus takes them). `--kinds` chooses what is published; the
default, `events,events/head,sensors`, is what the robots and their event generators said, so that
a fresh `lmid estimator` and `lmid supervisor` (and `lmid foxglove`, or `lmid watch`) can be rerun
on it. Add `policy,policy/active` to replay the recorded supervisor too (a robot runs what a policy
says: they are never sent unless asked for), `estimates` to replay the recorded estimates (for a
viewer, with no estimator running; the robots' own), `fleet` the recorded fleet estimates
(`lmid/fleet/...`, which a live `lmid pool` may be publishing: never sent unless asked for). The
other kinds are `diagnostics` and `raw`.

A replay never speaks for a live robot. Before it publishes anything it asks the network for the
liveliness tokens of each robot it would replay, and refuses in one line (exit 2) if a robot's
event generator or the robot itself is alive: its keys are a live robot's, and a recorded policy
or event there would reach it. It asks only about the robots it replays (`--robots`). It looks
again before each tick's messages: a robot whose process comes alive while the replay runs gets
nothing more, and the replay says so in one line (what went out before that look went out: a robot
that starts between two looks, at most a tick apart, can still receive that tick's messages). The
look counts a robot's own token, and a generator's token only for the robots the replay does not
stand in for (its own stand-in token has that key). `--as PREFIX` replays the recording under
other robot ids (`--as copy-` replays r1 as copy-r1: keys, messages and plants), which nothing
live answers to. Fleet estimates (`lmid/fleet/...`) are about the recorded robots and are not
replayed under `--as`.

Replaying under ids nothing live answers to, into a running system, is what a replay is for: a
running `lmid up`'s estimator counts the replayed robots, its supervisor decides for them and its
pool adds them to the fleet, exactly as it would live.

While it replays events, `replay` stands in for each robot's event generator, so an estimator
admits and counts the robot exactly as it would live: it holds the generator's liveliness token,
answers `lmid/<robot>/plant` with the plant attached to the recording, and answers
`lmid/<robot>/events/log` from the recording, up to the last seq replayed. Seqs the recording does
not hold are declared lost there (reason "not_recorded"), never invented.

What a rerun estimator reproduces: an estimate is a function of the events counted, in seq order,
and of the disabled sets of the policies they were counted under. So every recorded estimate that
the rerun also publishes at the same n_events is equal bit for bit in its deterministic fields (μ,
Π̃, counts, concentration, groups, the stopping rules, prior rows, gaps, the Π̃ intervals; μ under
the policy where both name the same active policy). Not reproducible: seq and t (the estimator's
clock) and the μ intervals (random posterior draws, refreshed once a second); and an estimate
published while the estimator had counted events of a policy version whose disabled set had not
reached it yet (its groups add up to less than its counts), which depends on timing, live or
replayed. `tests/integration/test_record_replay.py` checks exactly this.

After the last message it keeps answering for `--linger-s` seconds (default 5), then exits.
"""

from __future__ import annotations

import argparse
import functools
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from agents.common.bus import Bus, Sample
from agents.common.parsing import Parser
from agents.common.runtime import (
    StopFlag,
    add_zenoh_flags,
    open_bus,
    parse_selection,
    run_loop,
    serve_plant,
    zenoh_settings,
)
from protocol import inbound, keys, messages
from protocol.errors import InputError, Rejected
from protocol.plant import Plant
from protocol.recording import GAP_KIND, Entry, LogView, Recording

KINDS: dict[str, tuple[str, ...]] = {
    "events": ("event",),
    "events/head": ("head",),
    "policy": ("policy",),
    "policy/active": ("policy_active",),
    "sensors": messages.SENSORS,
    "estimates": ("pi_tilde", "mu", "status"),
    "diagnostics": ("diagnostics",),
    "raw": ("raw", "raw_ack"),
    "fleet": ("pi_tilde", "mu", "status"),  # on the fleet's keys: only when asked by name
}
DEFAULT_KINDS = ("events", "events/head", "sensors")
LIVE_AGENTS = ("eventgen", "robot")  # a robot with either of these alive is live: a replay must not speak for it
STREAMS = {"event", "raw", *messages.SENSORS}  # published plainly; every other kind is kept and answers gets
MAX_PER_TICK = 4000  # messages published between two looks at the queries waiting (and at who is live)
LOOK_TIMEOUT_S = 1.0  # a liveliness look not answered by then is answered with what came
LOOK_POLL_S = 0.002  # how soon to look at the bus again while a look is under way
MAX_EVENTS_PER_PAYLOAD = 2000  # as the event generator's log replies
LOG_REPLY_CHUNK = 2000


@dataclass(frozen=True)
class ReplayConfig:
    file: Path
    robots: tuple[str, ...] | None = None
    kinds: tuple[str, ...] = DEFAULT_KINDS
    speed: float = 1.0
    linger_s: float = 5.0
    rename: str = ""  # `--as`: a prefix for every replayed robot id

    def __post_init__(self) -> None:
        if self.robots is not None and not self.robots:
            raise InputError("--robots names no robot (use '*' for every robot)")
        for robot in self.robots or ():
            keys.check_id(robot)
        if self.rename and not all(ch.isalnum() or ch in "_-" for ch in self.rename):
            raise InputError(f"--as {self.rename!r}: a robot id prefix is letters, digits, '_' or '-'")
        unknown = sorted(set(self.kinds) - set(KINDS))
        if unknown or not self.kinds:
            raise InputError(f"--kinds: unknown {unknown}; choose among {', '.join(KINDS)}")
        if not self.speed > 0:
            raise InputError(f"--speed must be positive (inf: as fast as possible), got {self.speed}")
        if not 0 <= self.linger_s <= 3600:
            raise InputError(f"--linger-s must lie in [0, 3600], got {self.linger_s}")

    @property
    def message_kinds(self) -> set[str]:
        return {kind for name in self.kinds for kind in KINDS[name]}

    def wants(self, entry: Entry) -> bool:
        """Whether `entry` is replayed: its kind asked for, and on the fleet's keys only with `fleet`."""
        fleet = entry.robot == keys.FLEET
        if fleet:
            return "fleet" in self.kinds
        return any(entry.kind in KINDS[name] for name in self.kinds if name != "fleet")


class ReplayAgent:
    """Publishes recorded entries on schedule; serves the replayed robots' plants and logs."""

    def __init__(
        self,
        config: ReplayConfig,
        bus: Bus,
        recording: Recording,
        entries: list[Entry],
        stop: StopFlag,
        say: Callable[[str], None] = print,
    ) -> None:
        self.config, self.bus, self.stop, self.say = config, bus, stop, say
        self.queue = [e for e in entries if config.wants(e)]
        self.views: dict[str, LogView] = {}
        if "event" in config.message_kinds:
            self._stand_in(recording, entries)
        self.robots = {e.robot for e in self.queue} - {keys.FLEET}
        self.gone: set[str] = set()  # robots that came alive while the replay ran: nothing more for them
        self.answers: dict[str, list[str]] | None = None  # the look under way: tokens found, per agent
        self.looked = False  # a look has answered since the last tick's messages
        self.at = 0
        self.started: float | None = None
        self.finished: float | None = None
        self.first_ns = self.queue[0].log_time_ns if self.queue else 0
        self.published: dict[str, int] = {}
        self.refused = 0

    def _stand_in(self, recording: Recording, entries: list[Entry]) -> None:
        """Be the event generator of every robot whose events are replayed."""
        events: dict[str, list[dict]] = {}
        gaps: dict[str, list[dict]] = {}
        for entry in entries:
            if entry.kind == "event":
                events.setdefault(entry.robot, []).append(entry.fields)
            elif entry.kind == GAP_KIND:
                gaps.setdefault(entry.robot, []).append(entry.fields)
        for robot, robot_events in events.items():
            self.views[robot] = LogView(robot, robot_events, gaps.get(robot, []))
        for entry in entries:  # every acknowledged policy: the log's policy records
            if entry.kind == "policy_active" and entry.robot in self.views and entry.fields["version"] > 0:
                self.views[entry.robot].policies[entry.fields["version"]] = entry.fields
        for robot in sorted(self.views):
            plant = recording.plants.get(robot)
            if plant is None:
                self.say(f"lmid replay: {robot} has no plant in the recording: no estimator will count it")
                continue
            serve_plant(self.bus, robot, plant)
            self.bus.serve(keys.event_log(robot), self._answer_log)
            self.bus.token(keys.alive(robot, "eventgen"))

    def handle(self, sample: Sample, now: float) -> None:
        """Nothing is subscribed to: queries are answered by the bus."""

    def _look(self) -> None:
        """Ask for the live robots' tokens (one liveliness get per kind of process), without waiting."""
        self.answers = {}
        for agent in LIVE_AGENTS:
            pattern = keys.robot_pattern(None, "alive", agent)[0]
            self.bus.alive_keys_request(pattern, functools.partial(self._answered, agent), LOOK_TIMEOUT_S)

    def _answered(self, agent: str, found: list[str]) -> None:
        if self.answers is None:  # no look under way (each request answers once: not expected)
            return
        self.answers[agent] = found
        if len(self.answers) < len(LIVE_AGENTS):
            return
        live = {
            robot
            for agent, tokens in self.answers.items()
            for robot in map(keys.robot_of, tokens)
            if agent == "robot" or robot not in self.views  # a stand-in's generator token is its own
        }
        for robot in sorted((live & self.robots) - self.gone):
            self.gone.add(robot)
            self.say(f"lmid replay: {robot} came alive on this network: nothing more is replayed for it")
        self.answers, self.looked = None, True

    def tick(self, now: float) -> float:
        if not self.looked and self.at < len(self.queue):  # no message before a fresh look
            if self.answers is None:
                self._look()
            return LOOK_POLL_S
        self.looked = False
        if self.started is None:
            self.started = now
        due_ns = self.first_ns + (now - self.started) * self.config.speed * 1e9
        sent = 0
        while self.at < len(self.queue) and self.queue[self.at].log_time_ns <= due_ns and sent < MAX_PER_TICK:
            sent += self._publish_next(due_ns)
        if self.at < len(self.queue):
            ahead_s = (self.queue[self.at].log_time_ns - due_ns) / 1e9 / self.config.speed
            return 0.0 if sent >= MAX_PER_TICK else max(0.0, min(ahead_s, 0.1))
        if self.finished is None:
            self.finished = now
            self.say(f"lmid replay: {self.summary(now - self.started)}")
        if now >= self.finished + self.config.linger_s:
            self.stop.set()
        return 0.1

    def _publish_next(self, due_ns: float) -> int:
        """Publish the next entry, or the run of one robot's events that are due from there; how many."""
        entry = self.queue[self.at]
        if entry.kind != "event":
            self.at += 1
            self._send(entry.key, entry.kind, [entry.fields])
            return 1
        run = [entry.fields]
        self.at += 1
        while (
            self.at < len(self.queue)
            and len(run) < MAX_EVENTS_PER_PAYLOAD
            and self.queue[self.at].key == entry.key
            and self.queue[self.at].log_time_ns <= due_ns
        ):
            run.append(self.queue[self.at].fields)
            self.at += 1
        view = self.views.get(entry.robot)
        if view is not None:
            view.upto = max(view.upto, max(e["seq"] for e in run))
        self._send(entry.key, "event", run)
        return len(run)

    def _send(self, key: str, kind: str, items: list[dict[str, Any]]) -> None:
        if keys.robot_of(key) in self.gone:
            return
        bodies = [_body(item) for item in items]
        try:
            payload = messages.encode_many(kind, bodies) if kind == "event" else messages.encode(kind, bodies[0])
        except Rejected:  # recorded under another schema version, or damaged
            self.refused += len(items)
            return
        self.bus.publish(key, payload, latest=kind not in STREAMS)
        self.published[kind] = self.published.get(kind, 0) + len(items)

    def _answer_log(self, key: str, parameters: dict[str, str]) -> list[tuple[str, bytes]]:
        """A replay of the robot's log, as its event generator answers: event arrays, gap and policy maps."""
        try:
            query = inbound.replay_query(parameters)
        except Rejected:
            return []
        replies, run = [], []
        for kind, fields in self.views[keys.robot_of(key)].read_after(query.after, query.limit):
            if kind == "event":
                run.append(_body(fields))
                if len(run) < LOG_REPLY_CHUNK:
                    continue
            if run:
                replies.append((key, messages.encode_array("event", run)))
                run = []
            if kind == "gap":
                replies.append((key, messages.encode("gap", _body(fields))))
            elif kind == "policy":
                replies.append((key, messages.encode("policy_active", _body(fields))))
        if run:
            replies.append((key, messages.encode_array("event", run)))
        return replies

    def summary(self, wall_s: float) -> str:
        span_s = (self.queue[self.at - 1].log_time_ns - self.first_ns) / 1e9 if self.at else 0.0  # what went out
        total = sum(self.published.values())
        pace = f", {span_s / wall_s:.3g}× real time" if wall_s > 0 else ""
        refused = f"; {self.refused} refused" if self.refused else ""
        return (
            f"published {total} messages ({self.published.get('event', 0)} events of {len(self.views)} robots), "
            f"{span_s:.1f} s of recording in {wall_s:.1f} s{pace}{refused}"
        )

    def close(self, now: float) -> None:
        if self.finished is None and self.started is not None:
            self.say(f"lmid replay: stopped early: {self.summary(now - self.started)}")


def renamed(prefix: str, entries: list[Entry], plants: dict[str, Plant]) -> tuple[list[Entry], dict[str, Plant]]:
    """The entries and plants with every robot id prefixed (keys and `robot` fields); fleet entries
    left out. An id that the prefix makes invalid is an `InputError`."""
    if not prefix:
        return entries, plants
    names: dict[str, str] = {}

    def name(robot: str) -> str:
        if robot not in names:
            try:
                names[robot] = keys.check_id(prefix + robot)
            except keys.KeyExprError as exc:
                raise InputError(f"--as {prefix!r}: {exc}") from None
        return names[robot]

    out = []
    for entry in entries:
        robot = keys.robot_of(entry.key)
        if robot == keys.FLEET:
            continue
        key = "/".join((keys.ROOT, name(robot), *entry.key.split("/")[2:]))
        fields = {**entry.fields, "robot": name(robot)} if "robot" in entry.fields else entry.fields
        out.append(Entry(key, entry.kind, entry.log_time_ns, fields, entry.received_ns))
    return out, {name(robot): plant for robot, plant in plants.items()}


def live_robots(bus: Bus, robots: set[str]) -> list[str]:
    """Those of `robots` whose event generator or robot process holds its liveliness token now."""
    return sorted(r for r in robots if any(bus.alive(keys.alive(r, agent)) for agent in LIVE_AGENTS))


def refuse_live(bus: Bus, entries: list[Entry]) -> None:
    """`InputError` if any robot the replay would speak for (those of `entries`) is live on this network."""
    robots = {keys.robot_of(e.key) for e in entries} - {keys.FLEET}
    live = live_robots(bus, robots)
    if live:
        shown = ", ".join(live[:5]) + (f" and {len(live) - 5} more" if len(live) > 5 else "")
        raise InputError(
            f"{shown} {'is' if len(live) == 1 else 'are'} live on this network (event generator or robot alive): "
            "a replay would publish on its keys; replay under other ids with --as PREFIX"
        )


def _body(fields: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in fields.items() if k != "v"}


def _speed(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or inf, got {text!r}") from None
    if math.isnan(value):
        raise argparse.ArgumentTypeError("expected a number or inf, got nan")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="lmid replay", description=__doc__.split("\n\n")[0])
    parser.add_argument("file", type=Path, help="a recording made by `lmid record`")
    parser.add_argument("--speed", type=_speed, default=1.0, help="times faster than recorded (inf: at once)")
    parser.add_argument("--robots", default="*", help="robot ids separated by commas, or '*' for all (default)")
    parser.add_argument(
        "--kinds", default=",".join(DEFAULT_KINDS), help=f"what to publish, of {', '.join(KINDS)} (default %(default)s)"
    )
    parser.add_argument("--linger-s", type=float, default=5.0, help="keep answering queries this long after the end")
    parser.add_argument(
        "--as", dest="rename", default="", metavar="PREFIX", help="replay every robot as PREFIX<id> (e.g. copy-r1)"
    )
    add_zenoh_flags(parser)
    return parser


def config_from(args: argparse.Namespace) -> ReplayConfig:
    kinds = tuple(k for k in args.kinds.split(",") if k)
    return ReplayConfig(args.file, parse_selection(args.robots), kinds, args.speed, args.linger_s, args.rename)


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    config = config_from(args)
    recording = Recording.open(config.file)
    entries = list(recording.entries(config.robots))
    if not any(config.wants(e) for e in entries):
        raise InputError(f"{config.file} holds no {','.join(config.kinds)} messages of robots {config.robots or 'any'}")
    entries, recording.plants = renamed(config.rename, entries, recording.plants)
    say = lambda line: print(line, file=sys.stderr, flush=True)  # noqa: E731 - one line is clearer
    stop = StopFlag().install()
    with open_bus(zenoh_settings(args), stop) as bus:
        refuse_live(bus, [e for e in entries if config.wants(e)])
        agent = ReplayAgent(config, bus, recording, entries, stop, say)
        print(f"lmid replay: {config.file}, {len(agent.queue)} messages at {config.speed:g}×", flush=True)
        run_loop(bus, agent, stop, clock=time.monotonic)
    return 0
