"""Where a pass's tasks run: the Executor protocol, the in-process LocalExecutor (tests, debugging),
and ``in_order`` for results the driver must take in plan order. Ray's executor: ``ray_executor``."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any, Protocol

from flower_data.build.plan import BuildContext


class Executor(Protocol):
    """Runs one pass's tasks somewhere (in-process for tests, Ray for the job)."""

    def map(
        self, fn: Callable[[BuildContext, Any], dict[str, Any]], ctx: BuildContext, items: Sequence[Any], desc: str
    ) -> Iterator[tuple[int, dict[str, Any]]]:
        """Yield ``(position in items, result)`` as tasks finish, in any order."""
        ...


class LocalExecutor:
    """Serial, in-process executor with a tqdm bar (tests, debugging)."""

    def map(
        self, fn: Callable[[BuildContext, Any], dict[str, Any]], ctx: BuildContext, items: Sequence[Any], desc: str
    ) -> Iterator[tuple[int, dict[str, Any]]]:
        from tqdm import tqdm

        for i, item in enumerate(tqdm(items, desc=desc, unit="task", mininterval=1.0)):
            yield i, fn(ctx, item)


def in_order(results: Iterable[tuple[int, dict[str, Any]]]) -> Iterator[tuple[int, dict[str, Any]]]:
    """Re-order ``(i, result)`` pairs to i = 0, 1, 2, ... holding back only those that arrive early."""
    pending: dict[int, dict[str, Any]] = {}
    nxt = 0
    for i, r in results:
        pending[i] = r
        while nxt in pending:
            yield nxt, pending.pop(nxt)
            nxt += 1
    assert not pending, f"results missing for positions before {min(pending)}"
