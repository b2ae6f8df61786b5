"""One way for every long command to stop on Ctrl-C or SIGTERM.

Every long ``swarmguard`` command (``demo``, ``train``, ``experiment``, ``sitl``,
``gateway``, ``fly``, ``replay``) stops the same way on SIGINT (Ctrl-C) and SIGTERM:
it finishes what it was doing, writes its outputs from what was done, prints ONE
line ``interrupted: kept ...`` on stderr and exits with :data:`EXIT_INTERRUPTED` (130).

Three pieces, used by ``sim.sitl``, ``agents`` and ``bridge`` alike (this module
lives in the lowest package and imports only the standard library):

- :func:`sigterm_as_sigint` -- within it, SIGTERM raises ``KeyboardInterrupt`` in the
  main thread, the path Ctrl-C takes in synchronous code (training, replay);
- :func:`stop_signals` -- asyncio code: both signals call one callback (set a stop
  event) and the previous handlers come back afterwards;
- :class:`Interrupted` -- raised by a library function that was interrupted *after*
  writing its outputs (``kept``: what it wrote; ``result``: what it would have
  returned); :func:`interruptible` turns it (or a bare ``KeyboardInterrupt``) into
  the one line and exit status 130.
"""

from __future__ import annotations

import contextlib
import functools
import signal
import sys
import threading
from typing import Any, Callable, Iterable, Iterator

__all__ = ["EXIT_INTERRUPTED", "Interrupted", "interruptible", "interrupted_line", "sigterm_as_sigint", "stop_signals"]

EXIT_INTERRUPTED = 130
"""Exit status of every command stopped by SIGINT or SIGTERM (128 + SIGINT, the shell's convention)."""


def interrupted_line(kept: Iterable[str] = ()) -> str:
    """``interrupted: kept a, b`` (or ``interrupted: kept nothing``)."""
    items = [str(k) for k in kept if k]
    return "interrupted: kept " + (", ".join(items) if items else "nothing")


class Interrupted(KeyboardInterrupt):
    """Raised after an interrupted run wrote what it had. A ``KeyboardInterrupt``, so code that does
    not know it still stops.

    ``kept``: what was written (paths or short phrases); ``result``: what the function would have returned;
    ``signal_name``: SIGINT or SIGTERM when known."""

    def __init__(self, kept: Iterable[str] = (), result: Any = None, signal_name: str | None = None) -> None:
        self.kept = tuple(str(k) for k in kept if k)
        self.result = result
        self.signal_name = signal_name
        super().__init__(interrupted_line(self.kept))

    def line(self) -> str:
        return interrupted_line(self.kept)


def _raise_keyboard_interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


@contextlib.contextmanager
def sigterm_as_sigint() -> Iterator[None]:
    """Within: SIGTERM raises ``KeyboardInterrupt`` in the main thread, as Ctrl-C does. No-op off the main thread."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGTERM, _raise_keyboard_interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


@contextlib.contextmanager
def stop_signals(loop: Any, callback: Callable[[str], None]) -> Iterator[list[int]]:
    """asyncio: SIGINT and SIGTERM call ``callback(signal_name)`` on ``loop``; the previous Python handlers are
    restored on exit (``loop.remove_signal_handler`` alone would leave SIGTERM at its default, killing).

    Yields the signals installed (none off the main thread or where the loop cannot)."""
    installed: list[tuple[int, Any]] = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            old = signal.getsignal(sig)
            loop.add_signal_handler(sig, callback, sig.name)
            installed.append((sig, old))
        except (NotImplementedError, RuntimeError, ValueError):
            pass
    try:
        yield [s for s, _ in installed]
    finally:
        for sig, old in installed:
            try:
                loop.remove_signal_handler(sig)
                if old is not None:
                    signal.signal(sig, old)
            except (RuntimeError, ValueError):
                pass


def interruptible(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Decorate a command: SIGTERM behaves as Ctrl-C inside it, and an :class:`Interrupted` (or a bare
    ``KeyboardInterrupt``: interrupted before anything was written) prints its one line on stderr and exits
    with :data:`EXIT_INTERRUPTED`. ``functools.wraps`` keeps the signature (typer reads it)."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            with sigterm_as_sigint():
                return fn(*args, **kwargs)
        except Interrupted as exc:
            print(exc.line(), file=sys.stderr, flush=True)
            raise SystemExit(EXIT_INTERRUPTED) from None
        except KeyboardInterrupt:
            print(interrupted_line(), file=sys.stderr, flush=True)
            raise SystemExit(EXIT_INTERRUPTED) from None

    return wrapper
