"""Admission control: a bounded number at work, a FIFO queue with a wait limit, honest refusals."""

import asyncio

import pytest

from service.serving.admission import Admission, Overloaded


def run(coroutine):
    return asyncio.run(coroutine)


async def hold(admission: Admission, release: asyncio.Event, order: list[int], tag: int) -> None:
    async with admission.slot():
        order.append(tag)
        await release.wait()


def test_requests_over_the_limit_wait_their_turn_first_come_first_served():
    async def scenario():
        admission = Admission("test", limit=1, queue_length=3, wait_s=5)
        release, order = asyncio.Event(), []
        tasks = []
        for tag in range(4):
            tasks.append(asyncio.create_task(hold(admission, release, order, tag)))
            await asyncio.sleep(0)  # each arrives after the one before
        await asyncio.sleep(0.01)
        assert (admission.in_flight, admission.waiting, order) == (1, 3, [0])
        release.set()
        await asyncio.gather(*tasks)
        return order, admission

    order, admission = run(scenario())
    assert order == [0, 1, 2, 3]
    assert (admission.in_flight, admission.waiting) == (0, 0)


def test_a_full_queue_refuses_at_once_with_a_retry_after_of_at_least_one_second():
    async def scenario():
        admission = Admission("test", limit=1, queue_length=1, wait_s=5)
        release = asyncio.Event()
        first = asyncio.create_task(hold(admission, release, [], 0))
        second = asyncio.create_task(hold(admission, release, [], 1))
        await asyncio.sleep(0.01)
        assert (admission.in_flight, admission.waiting) == (1, 1)
        with pytest.raises(Overloaded) as refused:
            async with admission.slot():
                pass
        release.set()
        await asyncio.gather(first, second)
        return refused.value, admission

    refusal, admission = run(scenario())
    assert refusal.retry_after_s >= 1
    assert (admission.in_flight, admission.waiting) == (0, 0)


def test_a_wait_that_runs_out_is_refused_and_leaves_the_queue():
    async def scenario():
        admission = Admission("test", limit=1, queue_length=4, wait_s=0.05)
        release = asyncio.Event()
        first = asyncio.create_task(hold(admission, release, [], 0))
        await asyncio.sleep(0.01)
        with pytest.raises(Overloaded):
            async with admission.slot():
                pass
        waiting = admission.waiting
        release.set()
        await first
        return waiting, admission

    waiting, admission = run(scenario())
    assert waiting == 0 and admission.in_flight == 0


def test_a_waiter_that_is_cancelled_gives_up_its_place():
    async def scenario():
        admission = Admission("test", limit=1, queue_length=4, wait_s=5)
        release, order = asyncio.Event(), []
        first = asyncio.create_task(hold(admission, release, order, 0))
        await asyncio.sleep(0.01)
        gone = asyncio.create_task(hold(admission, release, order, 1))
        last = asyncio.create_task(hold(admission, release, order, 2))
        await asyncio.sleep(0.01)
        gone.cancel()
        release.set()
        await asyncio.gather(first, last)
        return order, admission

    order, admission = run(scenario())
    assert order == [0, 2] and admission.in_flight == 0


def test_retry_after_grows_with_the_work_ahead():
    admission = Admission("test", limit=2, queue_length=10, wait_s=1)
    admission._mean_service_s = 0.5
    admission.in_flight = 2
    quiet = admission.retry_after_s()
    admission._waiting.extend(object() for _ in range(10))  # type: ignore[misc]
    assert quiet == 1  # (2 at work + 0 queued + itself) x 0.5 s / 2 slots = 0.75 s -> 1 (whole seconds)
    assert admission.retry_after_s() == 4  # (2 + 10 + 1) x 0.5 s / 2 = 3.25 s -> 4


def test_a_refusal_keeps_room_in_the_queue_until_its_retry_time(monkeypatch):
    clock = [100.0]
    monkeypatch.setattr("service.serving.admission._now", lambda: clock[0])

    async def scenario():
        admission = Admission("test", limit=1, queue_length=1, wait_s=5)
        release, order = asyncio.Event(), []
        tasks = [asyncio.create_task(hold(admission, release, order, tag)) for tag in range(2)]
        await asyncio.sleep(0.01)
        assert (admission.in_flight, admission.waiting) == (1, 1)
        with pytest.raises(Overloaded) as refused:
            async with admission.slot():
                pass
        # The refused client comes back after its Retry-After: the promised room takes it.
        clock[0] += refused.value.retry_after_s
        tasks.append(asyncio.create_task(hold(admission, release, order, 2)))
        await asyncio.sleep(0.01)
        assert admission.waiting == 2
        # The room is used: the next arrival is refused, and its own promise expires unused.
        with pytest.raises(Overloaded) as again:
            async with admission.slot():
                pass
        clock[0] += again.value.retry_after_s + 1.5
        with pytest.raises(Overloaded):
            async with admission.slot():
                pass
        release.set()
        await asyncio.gather(*tasks)
        return order

    assert run(scenario()) == [0, 1, 2]
