"""Episodes labeled in worker processes, results back in episode order.

One function maps over a stream of episodes either in this process or in a pool of
spawned workers; each worker runs ``initializer(*initargs)`` once (a Pinocchio
``Data`` per arm, the label config) and then one call per episode. At most
``2 * workers`` episodes are in flight, so the parent holds a bounded number of
episodes whatever the dataset's size, and results come back in submission order:
the output is the serial one, whatever ``workers``.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from typing import Any

IN_FLIGHT_PER_WORKER = 2


def map_ordered[T, R](
    fn: Callable[[T], R],
    items: Iterable[T],
    workers: int,
    initializer: Callable[..., None],
    initargs: tuple[Any, ...] = (),
) -> Iterator[tuple[T, R]]:
    """Yield ``(item, fn(item))`` in the order of ``items``, over ``workers`` processes."""
    if workers < 1:
        raise ValueError(f"workers = {workers}: must be >= 1")
    if workers == 1:
        initializer(*initargs)
        for item in items:
            yield item, fn(item)
        return
    ctx = multiprocessing.get_context("spawn")  # torch and pinocchio threads do not survive fork
    with cf.ProcessPoolExecutor(workers, mp_context=ctx, initializer=initializer, initargs=initargs) as pool:
        inflight: deque[tuple[T, cf.Future[R]]] = deque()
        try:
            for item in items:
                inflight.append((item, pool.submit(fn, item)))
                if len(inflight) >= IN_FLIGHT_PER_WORKER * workers:
                    done, fut = inflight.popleft()
                    yield done, fut.result()
            while inflight:
                done, fut = inflight.popleft()
                yield done, fut.result()
        except BaseException:
            for _, fut in inflight:
                fut.cancel()
            raise


__all__ = ["map_ordered"]
