"""The Zenoh → asyncio hand-off (:class:`asfm.drivers.zenoh_io.BatchHandoff`): batches, and the
hold the daemon keeps between a tick and the next deadline."""

from __future__ import annotations

import asyncio
import threading

from asfm.drivers.zenoh_io import BatchHandoff


def _pushes(h: BatchHandoff, items) -> None:
    """Push from another thread, as Zenoh's callbacks do."""
    t = threading.Thread(target=lambda: [h.push(i) for i in items])
    t.start()
    t.join()


def test_items_wake_the_loop_in_batches_and_in_order():
    async def scenario():
        got: list[list[int]] = []
        h = BatchHandoff(asyncio.get_running_loop(), got.append)
        _pushes(h, range(5))
        await asyncio.sleep(0.05)
        assert [i for b in got for i in b] == [0, 1, 2, 3, 4]
        assert 1 <= len(got) <= 5
        n = len(got)
        _pushes(h, [5])
        await asyncio.sleep(0.05)
        assert got[n:] == [[5]]

    asyncio.run(scenario())


def test_held_items_wait_for_release_and_come_in_one_batch_then_batches_resume():
    async def scenario():
        got: list[list[int]] = []
        h = BatchHandoff(asyncio.get_running_loop(), got.append, max_held=100)
        h.hold()
        _pushes(h, range(10))
        await asyncio.sleep(0.05)
        assert got == []  # nothing woke the loop
        h.release()  # on the loop: handed over at once, in order
        assert got == [list(range(10))]
        _pushes(h, [10, 11])
        await asyncio.sleep(0.05)
        assert [i for b in got[1:] for i in b] == [10, 11]  # released: the loop wakes again
        h.release()  # nothing waiting: nothing handed over
        assert [i for b in got for i in b] == list(range(12))

    asyncio.run(scenario())


def test_a_hold_never_keeps_more_than_max_held_items_back():
    async def scenario():
        got: list[list[int]] = []
        h = BatchHandoff(asyncio.get_running_loop(), got.append, max_held=4)
        h.hold()  # and nobody releases it (a tick loop that stopped)
        _pushes(h, range(3))
        await asyncio.sleep(0.05)
        assert got == []
        _pushes(h, range(3, 10))
        await asyncio.sleep(0.05)
        assert [i for b in got for i in b] == list(range(10))[: sum(len(b) for b in got)]
        assert sum(len(b) for b in got) >= 10 - 3  # at most max_held − 1 still waiting
        h.release()
        assert [i for b in got for i in b] == list(range(10))

    asyncio.run(scenario())
