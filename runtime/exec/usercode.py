"""Calling the user's code: a time limit on each call (`call_limited`, for `rule(...)` and `module(...)`
policies, `runtime.policy.bind`), and where an exception it raised, or the limit stopped it, was (`raised_at`,
for the envs of `runtime.envs.user` too).

The limit works where the study calls policies. In the main thread of a process: `kprc run`'s own
process, the local pool's worker processes (`runtime.exec.executor`), and Ray's task workers (which run each
task on their main thread), it is SIGALRM (``setitimer``), which also breaks a blocking system call (a
sleep, a socket read, a lock's wait), and re-sent every `RETRY_S` past the limit, for code that catches
what it raises and carries on. In any other thread (a program that calls `runtime.api` from a thread of
its own), or under a timer someone else set, a watchdog thread raises it in the caller at its next
bytecode: code blocked inside one C call is not stopped there. Either way the call ends in the caller's
thread with `CallTimeout`, and nothing of the limit is left once it returns (no timer, the handler
restored, no exception pending).
"""

from __future__ import annotations

import ctypes
import signal
import threading
import traceback
from typing import Any, Callable, TypeVar

T = TypeVar("T")

DEFAULT_CALL_TIMEOUT = 60.0
"""Seconds a call of a `rule(...)` or `module(...)` policy may take (``kprc run --call-timeout``)."""

MAX_CALL_TIMEOUT = 7 * 86400
"""The longest limit that can be set (a week): beyond it, timers overflow."""

RETRY_S = 1.0
"""How often SIGALRM is re-sent once the limit has passed."""


class CallTimeout(BaseException):
    """Raised in a call of the user's code that ran past its limit. A BaseException, as KeyboardInterrupt
    is, so that the user's own ``except Exception`` does not swallow it."""


def call_limited(seconds: float | None, fn: Callable[..., T], *args: Any) -> T:
    """``fn(*args)``, stopped by `CallTimeout` once it has run ``seconds`` (None or 0: no limit); see the
    module docstring for how."""
    if not seconds:
        return fn(*args)
    if (hasattr(signal, "setitimer") and threading.current_thread() is threading.main_thread()
            and signal.getitimer(signal.ITIMER_REAL) == (0.0, 0.0)):
        return _by_alarm(seconds, fn, args)
    return _by_watchdog(seconds, fn, args)


def _by_alarm(seconds: float, fn: Callable[..., T], args: tuple) -> T:
    """`call_limited` in a main thread: SIGALRM's handler raises `CallTimeout` while ``fn`` runs."""
    inside = [True]

    def on_alarm(signum: int, frame: Any) -> None:
        if inside[0]:  # never once the call has returned: then the timer is being disarmed
            raise CallTimeout

    previous = signal.signal(signal.SIGALRM, on_alarm)
    try:
        try:
            signal.setitimer(signal.ITIMER_REAL, seconds, RETRY_S)
            return fn(*args)
        finally:
            inside[0] = False
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, signal.SIG_DFL if previous is None else previous)


def _set_async_exc(thread: ctypes.c_ulong, exc: ctypes.py_object) -> None:
    """Raise ``exc`` in ``thread`` at its next bytecode (a NULL ``exc``: drop one pending)."""
    ctypes.pythonapi.PyThreadState_SetAsyncExc(thread, exc)


def _by_watchdog(seconds: float, fn: Callable[..., T], args: tuple) -> T:
    """`call_limited` elsewhere: a timer thread raises `CallTimeout` in the caller's while ``fn`` runs."""
    caller = ctypes.c_ulong(threading.get_ident())
    lock, inside = threading.Lock(), [True]

    def fire() -> None:
        with lock:
            if inside[0]:
                _set_async_exc(caller, ctypes.py_object(CallTimeout))

    timer = threading.Timer(seconds, fire)
    timer.daemon = True
    timer.start()
    try:
        return fn(*args)
    finally:
        with lock:
            inside[0] = False
            _set_async_exc(caller, ctypes.py_object())  # NULL: a CallTimeout sent but not raised yet is dropped
        timer.cancel()


def raised_at(e: BaseException) -> str:
    """Where ``e`` was raised, or a `CallTimeout` stopped the call: ``file:line`` of the innermost frame
    outside this module (``?`` when there is none)."""
    frames = [f for f in traceback.extract_tb(e.__traceback__) if f.filename != __file__]
    return f"{frames[-1].filename}:{frames[-1].lineno}" if frames else "?"


def timed_out(seconds: float, e: CallTimeout, batch: int | None = None) -> str:
    """The end of the message of a call stopped by `CallTimeout` ``e``, on a ``batch`` of observations."""
    on = "" if batch is None else f" on a batch of {batch} observations"
    return (f"did not return within {seconds:g} s{on} (stopped at {raised_at(e)}); `kprc run --call-timeout SECONDS` "
            "sets the limit")
