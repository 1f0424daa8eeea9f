"""Running the samples: a local process pool (its workers die with the caller) or Ray."""

from __future__ import annotations

import contextlib
import os
import sys
import threading
import time
from typing import Any, Callable, Iterator, Sequence

from ..errors import InputError
from .samples import Sample, SampleError, run_sample


Progress = Callable[[int, int], None]


def _work(sample: Sample) -> tuple[bool, Any]:
    """Run a sample in a worker: (True, its row), or (False, the error as one line naming it).

    The error is returned, not raised, so that nothing but our own picklable
    types ever crosses the process or Ray boundary.
    """
    try:
        return True, run_sample(sample)
    except InputError as exc:
        if not exc.source.startswith(sample.label):
            exc = InputError(f"{sample.label}: {exc.source}" if exc.source else sample.label, exc.key, exc.message)
        return False, exc
    except Exception as exc:  # noqa: BLE001 - any failure is the sample's, reported as one line
        text = str(exc).strip()
        if text.startswith(f"{sample.label}: "):  # an error of ours that names the sample already (a UserCodeError): once is enough
            text = text[len(sample.label) + 2:]
        return False, SampleError(f"{sample.label}: {type(exc).__name__}" + (f": {text.splitlines()[0]}" if text else ""))


def _unwrap(result: tuple[bool, Any]) -> dict[str, Any]:
    ok, value = result
    if not ok:
        raise value
    return value


#: prctl(2) option: the signal a process gets when its parent dies (Linux).
PR_SET_PDEATHSIG = 1


def _worker_init(parent: int) -> None:
    """In each pool worker: exit when the main process goes; leave Ctrl-C and SIGTERM to it."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole process group: the main process handles it
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # not the CLI's handler, inherited through fork
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
    if os.getppid() != parent:  # the main process died before prctl
        os._exit(1)
    # Elsewhere (and if prctl failed): notice the parent's death within half a second.
    threading.Thread(target=_watch_parent, args=(parent,), name="ffbench-parent-watch", daemon=True).start()


def _watch_parent(parent: int) -> None:
    while True:
        time.sleep(0.5)
        if os.getppid() != parent:
            os._exit(1)


def _stop(pool) -> None:
    """Stop a process pool now: its workers are killed (a running sample is lost either way), pending work dropped."""
    for proc in list((getattr(pool, "_processes", None) or {}).values()):
        with contextlib.suppress(Exception):
            proc.kill()
    pool.shutdown(wait=True, cancel_futures=True)


def _local(samples: Sequence[Sample], workers: int) -> Iterator[dict[str, Any]]:
    if workers <= 1 or len(samples) <= 1:
        for s in samples:
            yield _unwrap(_work(s))
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    pool = ProcessPoolExecutor(max_workers=min(workers, len(samples)), mp_context=mp.get_context("fork"),
                               initializer=_worker_init, initargs=(os.getpid(),))
    try:
        futures = [pool.submit(_work, s) for s in samples]
        for f in as_completed(futures):
            yield _unwrap(f.result())
    except BrokenProcessPool:
        _stop(pool)
        raise SampleError("a worker process died while running a sample (killed, or out of memory?)") from None
    except BaseException:  # an error, Ctrl-C, SIGTERM, or the consumer closing the generator
        _stop(pool)
        raise
    pool.shutdown(wait=True)


#: How long a cluster's address may take to accept a connection before --address is refused.
CONNECT_TIMEOUT = 5.0


def check_address(address: str | None) -> None:
    """Refuse a Ray address that is malformed or where nothing listens, before anything runs.

    ``ray.init`` retries an unreachable cluster for minutes; here a TCP connection is tried once. "auto" and
    "local" (Ray's own names) and no address at all (a local Ray is started) are left to Ray.

    Raises:
        InputError: naming --address and what is wrong.
    """
    import socket

    if address is None or address in ("auto", "local"):
        return
    text = address.strip()
    scheme, sep, rest = text.partition("://")
    if not sep:
        scheme, rest = "", text
    elif scheme != "ray":
        raise InputError("--address", address, "expected HOST:PORT (a cluster's head node) or ray://HOST:PORT (Ray Client)")
    host, colon, port = rest.rstrip("/").rpartition(":")
    if not colon:
        host, port = rest.rstrip("/"), "10001" if scheme else ""
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise InputError("--address", address, "expected HOST:PORT (a cluster's head node) or ray://HOST:PORT (Ray Client)")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=CONNECT_TIMEOUT).close()
    except OSError as exc:
        reason = f"no answer in {CONNECT_TIMEOUT:g} s" if isinstance(exc, TimeoutError) else (exc.strerror or type(exc).__name__)
        raise InputError("--address", address, f"no Ray cluster reachable there ({reason}): start one with 'ray start --head', or leave --address out for a local Ray") from None


def _ray(samples: Sequence[Sample], address: str | None, workers: int | None) -> Iterator[dict[str, Any]]:
    try:
        import ray
    except ImportError:
        raise InputError("--executor", "ray", "Ray is not installed: pip install 'ffbench[ray]'") from None
    started = False
    if not ray.is_initialized():
        check_address(address)
        kwargs = {"address": address} if address else {"num_cpus": workers or os.cpu_count(), "include_dashboard": False}
        try:
            ray.init(log_to_driver=False, **kwargs)
        except ConnectionError as exc:  # something listens there, but no Ray cluster answered
            first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
            raise InputError("--address", str(address), f"{first}: start one with 'ray start --head', or leave --address out for a local Ray") from None
        started = True
    try:
        remote = ray.remote(num_cpus=1)(_work)
        pending = [remote.remote(s) for s in samples]
        try:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                for ref in done:
                    try:
                        result = ray.get(ref)
                    except ray.exceptions.RayError as exc:  # the task never returned: a worker or node died
                        first = (str(exc).strip().splitlines() or [""])[0]
                        raise SampleError(f"Ray: {type(exc).__name__}" + (f": {first}" if first else "")) from None
                    yield _unwrap(result)
        except BaseException:
            for ref in pending:
                with contextlib.suppress(Exception):
                    ray.cancel(ref, force=True)
            raise
    finally:
        if started:
            ray.shutdown()


def execute(samples: Sequence[Sample], executor: str = "local", workers: int | None = None, address: str | None = None) -> Iterator[dict[str, Any]]:
    """The rows of the samples, in completion order.

    Raises (while iterating):
        InputError: a sample's bad input, naming the sample.
        SampleError: a sample that failed otherwise, or a worker that died.
    """
    if executor == "ray":
        return _ray(samples, address, workers)
    return _local(samples, workers or os.cpu_count() or 1)
