"""A Ctrl-C that CasADi cannot swallow.

CasADi's Python binding looks for a pending signal (PyErr_CheckSignals) inside its own
loops, an integrator's right-hand side among them, but only in the main thread. When it
finds one, the KeyboardInterrupt that Python's handler raises is caught by CasADi and
turned into a failed call: `rhs failed: KeyboardInterrupt` on stderr, then a RuntimeError
(`CV_RHSFUNC_FAIL`), or a SystemError when it lands in a DM conversion. An interrupt then
reads as an integrator failure, and the caller goes on.

`interruptible(fn, ...)` runs the call in a short-lived thread while the main thread
waits for it. CasADi in that thread never looks for signals, so the signal stays with the
main thread, where Python raises KeyboardInterrupt once the waiting is interrupted. The
call itself cannot be cancelled (CasADi has no such call), and its integrator must not be
used by two threads at once, so the interrupt is raised when the call has returned: at
most one simulation later.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")


def interruptible(fn: Callable[..., T], /, *args, cancel: Callable[[], None] | None = None, **kwargs) -> T:
    """fn(*args, **kwargs), such that a KeyboardInterrupt arriving meanwhile is raised here once it returns.

    Called from a thread other than the main one (where CasADi never checks for signals, and no signal is
    delivered), or where SIGINT has a handler other than Python's own (a command's GracefulStop, which decides
    itself where a Ctrl-C may raise), it is a plain call: no thread is started. `cancel`: called (in the main
    thread) when the interrupt arrives, to cut a long call short (an optimiser whose callbacks then return at
    once).

    Returns
    -------
    object
        What fn returns; its exception is the caller's.

    Raises
    ------
    KeyboardInterrupt
        A signal's KeyboardInterrupt (Python's default SIGINT handler, or a handler that raises it) that arrived
        while fn ran; fn's own result or error is then dropped.
    """
    if threading.current_thread() is not threading.main_thread() \
            or signal.getsignal(signal.SIGINT) is not signal.default_int_handler:
        return fn(*args, **kwargs)
    out: dict = {}

    def body() -> None:
        try:
            out["value"] = fn(*args, **kwargs)
        except BaseException as exc:  # handed to the caller
            out["error"] = exc

    run_to_end(body, "delta-casadi-call", cancel)
    if "error" in out:
        raise out["error"]
    return out["value"]


POLL = 0.05  # s: how soon a waiting thread sees an interrupt that another thread received
_WAITING: set[int] = set()  # threads blocked in run_to_end: they hold no lock, so a fork beside them is safe


@contextlib.contextmanager
def waiting():
    """This thread only waits meanwhile (for another thread to end), holding no lock (`waiting_threads`)."""
    me = threading.get_ident()
    _WAITING.add(me)
    try:
        yield
    finally:
        _WAITING.discard(me)


def waiting_threads() -> int:
    """How many threads are only waiting for another to end (run_to_end)."""
    return len(_WAITING)


def run_to_end(target: Callable[[], None], name: str, cancel: Callable[[], None] | None = None) -> None:
    """target() in a new thread, waited for to its end even through a KeyboardInterrupt (which is raised once it has
    ended): its CasADi call must not run on beside the caller's next one. `cancel`: called once, at the first
    interrupt (a later interrupt meanwhile does not cut it short).

    The end is an Event the thread sets, not Thread.join: in Python 3.11 a KeyboardInterrupt inside join() can mark
    a thread that still runs as stopped (the next join returns at once). It is waited for in POLL slices. An
    interrupt inside Thread.start, where it is not known whether the thread runs, is settled by a gate: the thread
    runs target only if it passes the gate before the caller closes it."""
    done, began = threading.Event(), threading.Event()
    gate, closed = threading.Lock(), [False]

    def body() -> None:
        try:
            with gate:
                if closed[0]:
                    return  # the caller gave it up: target never runs
                began.set()
            target()
        finally:
            done.set()

    interrupt: BaseException | None = None
    cancelled = False

    def settle(exc: BaseException) -> None:
        nonlocal interrupt, cancelled
        interrupt = interrupt or exc
        while cancel is not None and not cancelled:
            try:
                cancel()
                cancelled = True
            except KeyboardInterrupt:  # another one inside cancel(): call it again, to its end
                continue

    t = threading.Thread(target=body, name=name, daemon=True)
    with waiting():
        try:
            t.start()  # waits for the thread to run: an interrupt can land here too
        except KeyboardInterrupt as exc:
            while True:
                try:
                    if not began.wait(1.0):  # a started thread passes the gate within microseconds
                        with gate:
                            closed[0] = not began.is_set()
                    break
                except KeyboardInterrupt:
                    continue
            if closed[0]:
                raise  # target never runs: nothing to wait for
            settle(exc)
        while True:
            try:
                # in slices: a process's signal may be taken by another thread, and only this one's next
                # bytecode, not its blocked wait, runs the handler that raises KeyboardInterrupt
                while not done.wait(POLL):
                    pass
                break
            except KeyboardInterrupt as exc:  # the call goes on: wait for it, then raise (a later one adds nothing)
                settle(exc)
    if interrupt is not None:
        raise interrupt


def caused_by_interrupt(exc: BaseException) -> bool:
    """Whether `exc` is, or was raised while handling, a KeyboardInterrupt (a SystemError from a CasADi
    conversion that a signal's handler interrupted carries it as its cause)."""
    seen: set[int] = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        if isinstance(e, KeyboardInterrupt):
            return True
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return False
