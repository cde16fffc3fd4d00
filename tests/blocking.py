"""Running a call that may block (a read of a FIFO) so that a regression fails its test instead of
hanging the suite."""

import threading


def in_thread(fn, timeout=20):
    """(still running after timeout, {"value" or "error": ...})."""
    box = {}

    def target():
        try:
            box["value"] = fn()
        except BaseException as exc:  # noqa: BLE001 - handed back to the test
            box["error"] = exc

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    thread.join(timeout)
    return thread.is_alive(), box
