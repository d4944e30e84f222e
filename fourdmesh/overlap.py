"""One independent stage on the second core while the caller carries on (``run_design``'s overlap).

The design's later stages are Python and C code that holds the GIL (libigl's distance queries,
the rod simulation's assembly), so a thread would only take turns with the caller. A forked
child runs the stage on its own core from the same memory (nothing is copied until written)
and sends its result back pickled through a pipe; the caller collects it when it needs it.

The result is the one the same call would give in the caller: the child runs the same code on
the same data. It falls back to running the call in the caller -- same result, only later --
where forking is not safe or not useful: not Linux, one usable core, other Python threads
alive (the TUI's workers: a child of a threaded process may inherit a held lock), or
``FOURDMESH_NO_FORK`` set. A child that dies without an answer is also replaced by a call in
the caller. An exception in the child is raised by :meth:`Background.result`, as the call
would have raised it.

Sharing the cores also means not fighting over them: :func:`design_quiet` keeps BLAS to one
thread per process for a design, and the cyclic collector out of it.
"""

from __future__ import annotations

import contextlib
import gc
import os
import pickle
import signal
import sys
import threading
from typing import Any, Callable


def can_fork() -> bool:
    """Whether :class:`Background` forks here (else it runs the call in :meth:`~Background.result`)."""
    if not sys.platform.startswith("linux") or os.environ.get("FOURDMESH_NO_FORK"):
        return False
    if threading.active_count() > 1:
        return False
    try:
        return len(os.sched_getaffinity(0)) > 1
    except OSError:
        return (os.cpu_count() or 1) > 1


def _die_with(parent: int) -> None:
    """Have the kernel kill this child when its parent dies (SIGTERM, SIGKILL, a closed terminal),
    so that no orphan keeps a core busy; and leave at once if the parent is already gone."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
    if os.getppid() != parent:
        os._exit(1)


class Background:
    """``fn(*args)`` started now (in a child when :func:`can_fork`); :meth:`result` waits for it.

    Call :meth:`result` or :meth:`cancel` exactly once; a ``with`` block cancels on the way out
    if neither was called (an exception in the caller must not leave the child running).
    ``answered`` says, after :meth:`result`, whether the value came from the child.
    """

    def __init__(self, fn: Callable[..., Any], *args: Any):
        self._fn, self._args = fn, args
        self._pid: int | None = None
        self._fd: int | None = None
        self._done = False
        self.answered = False
        if can_fork():
            self._start()

    def _start(self) -> None:
        # Text still buffered at the fork would be written twice, once by each process.
        with contextlib.suppress(AttributeError, OSError, ValueError):  # no stream, or a closed one
            sys.stdout.flush()
        with contextlib.suppress(AttributeError, OSError, ValueError):
            sys.stderr.flush()
        parent = os.getpid()
        r, w = os.pipe()
        pid = os.fork()
        if pid == 0:  # the child: compute, answer, leave without running the parent's exit handlers
            code = 0
            try:
                os.close(r)
                signal.signal(signal.SIGINT, signal.SIG_DFL)  # Ctrl-C ends the child with the parent
                _die_with(parent)
                try:
                    answer = ("ok", self._fn(*self._args))
                except BaseException as exc:  # noqa: BLE001 - handed to the parent to raise
                    answer = ("raise", exc)
                try:
                    data = pickle.dumps(answer, protocol=pickle.HIGHEST_PROTOCOL)
                except Exception:  # noqa: BLE001 - an unpicklable answer: the parent computes it itself
                    data = b""
                with os.fdopen(w, "wb") as fh:
                    fh.write(data)
            except BaseException:  # noqa: BLE001 - whatever happens, the child must not return
                code = 1
            finally:
                os._exit(code)
        os.close(w)
        self._pid, self._fd = pid, r

    @property
    def forked(self) -> bool:
        return self._pid is not None

    def result(self) -> Any:
        """The call's return value (or its exception, raised here)."""
        if self._done:
            raise RuntimeError("Background.result: already collected")
        self._done = True
        if self._pid is None:
            return self._fn(*self._args)
        chunks = []
        try:
            with os.fdopen(self._fd, "rb") as fh:
                self._fd = None
                while chunk := fh.read(1 << 20):
                    chunks.append(chunk)
            os.waitpid(self._pid, 0)
            self._pid = None
        except BaseException:  # e.g. Ctrl-C while waiting (or reaping): the child goes too, and is reaped
            self._stop_child()
            raise
        data = b"".join(chunks)
        if not data:  # the child died or could not pickle its answer: compute it here
            return self._fn(*self._args)
        try:
            status, value = pickle.loads(data)
        except Exception:  # noqa: BLE001 - e.g. an exception class that does not unpickle
            return self._fn(*self._args)
        self.answered = True
        if status == "raise":
            raise value
        return value

    def cancel(self) -> None:
        """Stop the child (if any) without waiting for its answer."""
        self._done = True
        self._stop_child()

    def _stop_child(self) -> None:
        if self._pid is not None:
            try:
                os.kill(self._pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            try:
                os.waitpid(self._pid, 0)
            except ChildProcessError:
                pass
            self._pid = None
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> Background:
        return self

    def __exit__(self, *exc) -> None:
        if not self._done:
            self.cancel()


@contextlib.contextmanager
def paused_gc():
    """The cyclic garbage collector paused for a design's stages (then as it was).

    A design allocates a few hundred thousand small objects (G-code lines, toolpaths, rows) and
    makes almost no reference cycles; the collector's passes over them cost 0.1-0.25 s of a 100k-face
    design's ~2 s. Reference counting still frees everything as usual; cycles wait for the next pass.
    Only in the main thread (the CLI's): the switch is the whole process's, and two designs in
    threads (the TUI's workers) could otherwise leave it off when they overlap.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


@contextlib.contextmanager
def single_blas_thread(controller=None):
    """numpy's and scipy's BLAS on one thread (then as they were).

    Two cases measured on this 2-core machine. SuperLU's supernodes are small blocks that
    threading does not speed up, and on a busy machine the idle threads' spin-waiting made the
    factorization 5-10x slower and erratic (0.6 s to 9.6 s for the same 100k-face disk). And a
    design's other BLAS calls are small products (rasters turned into the pattern frame, the
    layout's fits) that a second thread does not speed up either, while a :class:`Background`
    child holds the other core: the 100k-face lampshade's whole design took 1.38 s against
    1.47 s with two BLAS threads (best of three, interleaved). threadpoolctl finds every BLAS
    loaded in the process (numpy's and scipy's own OpenBLAS copies alike); a child forked
    inside inherits the setting. ``controller``: one :func:`blas_controller` for several uses
    (its search of the loaded libraries takes 2 ms).
    """
    with (controller or blas_controller()).limit(limits=1, user_api="blas"):
        yield


@contextlib.contextmanager
def design_quiet():
    """A design's stages with the collector paused and BLAS on one thread (:func:`paused_gc`,
    :func:`single_blas_thread`), in the main thread only: both are the whole process's, and two
    designs in threads (the TUI's workers, which never fork) could leave them as the other set them."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    with paused_gc(), single_blas_thread():
        yield


def blas_controller():
    """threadpoolctl's controller of the BLAS libraries loaded, scipy's among them."""
    import scipy.sparse.linalg  # noqa: F401 - its BLAS loaded before the libraries are listed
    from threadpoolctl import ThreadpoolController

    return ThreadpoolController()
