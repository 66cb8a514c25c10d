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

import threading
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")


def interruptible(fn: Callable[..., T], /, *args, cancel: Callable[[], None] | None = None, **kwargs) -> T:
    """fn(*args, **kwargs), such that a KeyboardInterrupt arriving meanwhile is raised here once it returns.

    Called from a thread other than the main one (where CasADi never checks for signals, and no signal is
    delivered), it is a plain call. `cancel`: called (in the main thread) when the interrupt arrives, to cut a long
    call short (an optimiser whose callbacks then return at once).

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
    if threading.current_thread() is not threading.main_thread():
        return fn(*args, **kwargs)
    out: dict = {}

    def body() -> None:
        try:
            out["value"] = fn(*args, **kwargs)
        except BaseException as exc:  # handed to the caller
            out["error"] = exc

    t = threading.Thread(target=body, name="delta-casadi-call", daemon=True)
    t.start()
    interrupt: BaseException | None = None
    while True:
        try:
            t.join()
            break
        except KeyboardInterrupt as exc:  # the call goes on: wait for it, then raise (a later one adds nothing)
            if interrupt is None and cancel is not None:
                cancel()
            interrupt = interrupt or exc
    if interrupt is not None:
        raise interrupt
    if "error" in out:
        raise out["error"]
    return out["value"]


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
