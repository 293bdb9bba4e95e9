"""One daemon per drone on a site: a second one for the same drone refuses to start.

Two daemons flying one drone would both command its vehicle. Each daemon holds the liveliness
token ``asfm/<site>/<drone>/daemon`` (``Keys.daemon``) while it runs; a starting daemon that finds
it live says so in one line and exits 2, before it opens its vehicle link. Another drone's daemon
on the same site starts, and the token is gone when its daemon stops, so a restart is not refused.
"""

from __future__ import annotations

import asyncio
import logging
import socket

from daemon_rig import free_port, run

from asfm.daemon.config import load_config
from asfm.daemon.runtime import Daemon
from asfm.drivers.zenoh_io import make_config, open_session
from asfm.schemas import Keys


def _daemon(endpoint: str, mode: str, drone: str) -> Daemon:
    cfg = load_config(None, {"drone": drone, "bodies": {"drone": drone},
                             "mavlink": {"url": f"udpin:127.0.0.1:{free_port(socket.SOCK_DGRAM)}"}})
    return Daemon(cfg, zenoh_config=make_config(mode, endpoint=endpoint))


def _live(session, key: str) -> bool:
    return any(r.ok is not None for r in session.liveliness().get(key, timeout=1.0))


def test_a_second_daemon_for_the_same_drone_refuses_and_another_drone_starts(caplog):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    keys1, keys2 = Keys("lab", "drone1"), Keys("lab", "drone2")

    async def main():
        first = _daemon(endpoint, "listen", "drone1")
        task = asyncio.ensure_future(first.run())
        watcher = None
        try:
            for _ in range(100):  # the first one's session up and its token declared
                await asyncio.sleep(0.1)
                if watcher is None:
                    try:
                        watcher = await asyncio.to_thread(
                            open_session, make_config("connect", endpoint=endpoint, connect_timeout_ms=500),
                            what="test")
                    except Exception:
                        continue
                if await asyncio.to_thread(_live, watcher, keys1.daemon):
                    break
            else:
                raise AssertionError("the first daemon's token never appeared")
            # The same drone again: refused in one line, exit 2, its vehicle link never opened
            second = _daemon(endpoint, "connect", "drone1")
            with caplog.at_level(logging.ERROR, logger="asfm.daemon.runtime"):
                assert await asyncio.wait_for(second.run(), 20.0) == 2
            lines = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
            assert lines == [f"drone 'drone1' on site 'lab' is already flown by another asfm daemon (its "
                             f"token {keys1.daemon} is live): one daemon per drone; stop it or give this "
                             "config another `drone` name"]
            assert not second.vehicle.state().connected
            assert not task.done()  # the first flies on
            # Another drone on the same site starts and holds its own token (seen from the first
            # daemon's session, the one it is linked to); stopped, its token is gone and it starts
            # again
            for attempt in range(2):
                other = _daemon(endpoint, "connect", "drone2")
                t2 = asyncio.ensure_future(other.run())
                for _ in range(100):
                    await asyncio.sleep(0.1)
                    assert not t2.done(), f"drone2's daemon stopped: {t2.result()}"
                    if getattr(other, "_session", None) is not None and await asyncio.to_thread(
                            _live, first._session, keys2.daemon):
                        break
                else:
                    raise AssertionError(f"the other drone's daemon did not start (attempt {attempt})")
                other.stop()
                assert await asyncio.wait_for(t2, 10.0) == 0
                for _ in range(50):
                    if not await asyncio.to_thread(_live, first._session, keys2.daemon):
                        break
                    await asyncio.sleep(0.1)
                else:
                    raise AssertionError("drone2's token outlived its daemon")
        finally:
            first.stop()
            assert await asyncio.wait_for(task, 10.0) == 0
            if watcher is not None:
                await asyncio.to_thread(watcher.close)

    run(main(), timeout_s=90.0)
