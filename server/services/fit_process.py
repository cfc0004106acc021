"""The background magnetometer fits' helper process: banks evaluated off the server's GIL.

A full bank's fit takes 14 to 16 ms of numpy and Python (docs/heading-aids.md); on the
heading-aids worker thread it held the GIL for most of that, so the reader, the
processing thread and the event loop waited behind it. :class:`FitProcess` runs
:func:`fusion.background_magcal.evaluate_bank` in a helper process instead: the worker
thread sends the :class:`~fusion.background_magcal.BankFit` (pickled, about 400 kB for a
full bank) over a socket pair framed by ``multiprocessing``'s ``Connection`` and waits
for the :class:`~fusion.background_magcal.BankEvaluation` without holding the GIL. The
calibrator decides on the adoption as before, so the fits and adoptions are the same as
in the thread (``tests/test_fit_process.py``).

The helper is a fresh interpreter (``python -m`` this module: nothing of the server's
threads is copied into it) in a session of its own (Ctrl-C in the server's terminal
stops the server, which stops the helper), with the server's environment (one BLAS
thread in ``mocap serve``). It ends at end of file on its socket, so it does not outlive
a server killed with ``kill -9``. When it cannot be started, dies, or answers nothing
within :data:`EVALUATION_TIMEOUT_S`, the fits go on in the worker thread (logged once,
:attr:`FitProcess.failure` says why); an error raised by the evaluation itself is raised
again in the caller, as it would have been in the thread.
"""

from __future__ import annotations

import logging
import pickle
import socket
import subprocess
import sys
import threading
from multiprocessing.connection import Connection

from ahrs_mocap.fusion.background_magcal import BankEvaluation, BankFit, evaluate_bank

log = logging.getLogger(__name__)

#: Longest wait for one evaluation, s (a full bank takes about 15 ms).
EVALUATION_TIMEOUT_S = 30.0
#: Longest wait for the helper to end once its socket is closed, s.
STOP_TIMEOUT_S = 5.0


class FitProcess:
    """One helper process evaluating banks for every node's calibrator (thread-safe: one
    evaluation at a time), started at the first evaluation after :meth:`start`. Before
    :meth:`start`, after :meth:`stop` and once it failed, :meth:`evaluate` runs in the
    calling thread."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._process: subprocess.Popen[bytes] | None = None
        self._connection: Connection | None = None
        self._enabled = False  # between start() and stop()
        #: why the helper is not used any more (None: it is, or was never started)
        self.failure: str | None = None
        #: evaluations the helper answered
        self.evaluations = 0

    @property
    def pid(self) -> int | None:
        process = self._process
        return None if process is None else process.pid

    def start(self) -> None:
        """Evaluate in the helper from now on; it is started at the first evaluation (a
        server whose nodes never bank enough samples for a fit starts none)."""
        with self._lock:
            self._enabled = True

    def _spawn(self) -> None:
        """Start the helper (lock held)."""
        ours, theirs = socket.socketpair()
        try:
            self._process = subprocess.Popen(
                [sys.executable, "-m", __name__, str(theirs.fileno())],
                pass_fds=[theirs.fileno()], start_new_session=True,
                stdin=subprocess.DEVNULL)
        except OSError as exc:
            ours.close()
            self._fail(f"could not start: {exc}")
            return
        finally:
            theirs.close()
        self._connection = Connection(ours.detach())

    def evaluate(self, bank: BankFit) -> BankEvaluation:
        """``evaluate_bank(bank)``, in the helper while it works, else here."""
        with self._lock:
            if self._enabled and self._process is None and self.failure is None:
                self._spawn()
            connection = self._connection
            if connection is not None:
                try:
                    connection.send_bytes(pickle.dumps(bank, protocol=pickle.HIGHEST_PROTOCOL))
                    if not connection.poll(EVALUATION_TIMEOUT_S):
                        raise TimeoutError(f"no answer within {EVALUATION_TIMEOUT_S:g} s")
                    answer = pickle.loads(connection.recv_bytes())
                except (OSError, EOFError, pickle.UnpicklingError) as exc:
                    self._fail(f"{type(exc).__name__}: {exc}")
                else:
                    if isinstance(answer, BankEvaluation):
                        self.evaluations += 1
                        return answer
                    raise RuntimeError(f"background fit failed in the helper: {answer[1]}")
        return evaluate_bank(bank)

    def stop(self) -> None:
        """Close the helper's socket and wait for it to end (killed after
        STOP_TIMEOUT_S)."""
        with self._lock:
            self._enabled = False
            self._close()

    def _fail(self, why: str) -> None:
        """The helper is not used any more (lock held): the fits run in the thread."""
        self.failure = why
        log.warning("background fits' helper process: %s; the fits run in the server "
                    "from now on", why)
        self._close()

    def _close(self) -> None:
        connection, self._connection = self._connection, None
        process, self._process = self._process, None
        if connection is not None:
            connection.close()
        if process is not None:
            try:
                process.wait(timeout=STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()


def _main(fd: int) -> None:
    connection = Connection(fd)
    while True:
        try:
            request = connection.recv_bytes()
        except (EOFError, OSError):  # the server closed its end, or died
            return
        try:
            answer: object = evaluate_bank(pickle.loads(request))
        except Exception as exc:  # noqa: BLE001 - raised again in the server
            answer = ("error", repr(exc))
        try:
            connection.send_bytes(pickle.dumps(answer, protocol=pickle.HIGHEST_PROTOCOL))
        except OSError:
            return


if __name__ == "__main__":
    _main(int(sys.argv[1]))
