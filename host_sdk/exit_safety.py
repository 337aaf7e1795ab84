"""Process-wide exit safety: every open ``Pupper`` is disarmed at interpreter exit (atexit,
which also covers a script dying of an exception) and on SIGINT/SIGTERM (handlers installed
from the main thread, chained to the previous ones)."""
import atexit
import os
import signal
import threading
import weakref

SIGNAL_DISARM_TIMEOUT_S = 0.3

_LIVE = weakref.WeakSet()
_HOOK_LOCK = threading.Lock()
_ATEXIT_INSTALLED = False
_PREVIOUS_HANDLERS = {}


def _close_all_at_exit():
    for client in list(_LIVE):
        try:
            client.close()
        except Exception:
            pass


def _disarm_all(timeout_s):
    for client in list(_LIVE):
        try:
            client._safe_disarm(timeout_s)
        except Exception:
            pass


def _signal_handler(signum, frame):
    _disarm_all(SIGNAL_DISARM_TIMEOUT_S)
    prev = _PREVIOUS_HANDLERS.get(signum)
    if callable(prev):
        prev(signum, frame)
    elif prev == signal.SIG_IGN:
        return
    else:  # SIG_DFL (or None: set from C): do what the default would have done
        signal.signal(signum, signal.SIG_DFL)
        os.kill(os.getpid(), signum)


def _install_exit_hooks(handle_signals):
    global _ATEXIT_INSTALLED
    with _HOOK_LOCK:
        if not _ATEXIT_INSTALLED:
            atexit.register(_close_all_at_exit)
            _ATEXIT_INSTALLED = True
        if not handle_signals or threading.current_thread() is not threading.main_thread():
            return
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                current = signal.getsignal(sig)
            except (ValueError, OSError):
                continue
            if current is _signal_handler:
                continue
            try:
                signal.signal(sig, _signal_handler)
            except (ValueError, OSError):
                continue
            _PREVIOUS_HANDLERS[sig] = current


def register(client, handle_signals):
    """Disarm ``client`` at exit (and on SIGINT/SIGTERM with ``handle_signals``)."""
    _LIVE.add(client)
    _install_exit_hooks(handle_signals)


def unregister(client):
    """``client`` closed: nothing to do for it at exit."""
    _LIVE.discard(client)
