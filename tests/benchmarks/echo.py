"""A raw zenoh echo, the round-trip baseline: `python -m tests.benchmarks.echo ENDPOINT`.

Every payload put on `bench/echo/in` is put back on `bench/echo/out`, with no decoding at all.
"""

from __future__ import annotations

import queue
import sys

import zenoh

from agents.common.runtime import ZenohSettings, client_config


def main(endpoint: str) -> None:
    with zenoh.open(client_config(ZenohSettings((endpoint,)))) as session:
        inbox: queue.Queue[bytes] = queue.Queue()
        subscriber = session.declare_subscriber("bench/echo/in", lambda s: inbox.put(s.payload.to_bytes()))
        publisher = session.declare_publisher("bench/echo/out")
        token = session.liveliness().declare_token("bench/echo/alive")
        while (payload := inbox.get()) != b"stop":
            publisher.put(payload)
        for entity in (token, publisher, subscriber):
            entity.undeclare()


if __name__ == "__main__":
    main(sys.argv[1])
