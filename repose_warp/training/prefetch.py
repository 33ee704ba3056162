"""Synthetic batches made ahead, on a CUDA side stream by a worker thread, while the current step runs.

A synthetic batch costs the host a few milliseconds of Python and torch dispatch (about 140 launches at batch 16)
and the GPU under one: made in line, it stalls the GPU once per step. :class:`BatchPrefetcher` makes the batches
of the next step indices in a background thread, on its own CUDA stream; :meth:`BatchPrefetcher.get` hands a batch
to the caller's stream (the stream waits for the batch's work, and the batch's tensors are marked as used there,
so that the caching allocator keeps them until that stream is done). The batches are the generator's own
(``SyntheticGenerator.batch(index, size)`` is a function of the index), so prefetching changes no sample. On the
CPU there is nothing to overlap: :meth:`~BatchPrefetcher.get` calls the generator in line.

A worker thread shares the interpreter lock with the training step, which is itself bound by the host: the
thread's Python delays the step's. :class:`ProcessBatchPrefetcher` makes the batches in a spawned process instead
(its own interpreter and CUDA context), which writes them into a few slots of shared memory (CUDA IPC on a GPU,
shared host memory on the CPU); :meth:`ProcessBatchPrefetcher.get` copies a slot into tensors of the caller's own
and hands the slot back. Ready and free slots are signalled with interprocess CUDA events, so neither side waits
on the host for the other's GPU work. :func:`make_prefetcher` picks one of the three ways.
"""

from __future__ import annotations

import dataclasses
import queue
import threading
import traceback

import torch

__all__ = ["BatchPrefetcher", "ProcessBatchPrefetcher", "make_prefetcher", "PREFETCH_MODES"]

PREFETCH_MODES = ("thread", "process", "none")


class BatchPrefetcher:
    """Batches ``start, start + 1, ...`` of ``generator`` (``batch(index, size)``), made ``depth`` ahead.

    Args:
        generator: a :class:`~repose_warp.data.synthetic.SyntheticGenerator` (any object with ``batch(index, size)``
            and a ``device``).
        size: samples per batch.
        start: the first index :meth:`get` will be asked for.
        depth: batches made ahead (>= 1). Each holds a batch's images (16 x 3 x 256 x 256 float32: 12 MiB).
        threaded: make the batches in a worker thread (default: on CUDA only; True on the CPU is for tests).

    Call :meth:`get` with consecutive indices from ``start`` on; :meth:`close` (or the context manager) stops the
    worker. An exception in the worker is raised by the :meth:`get` that would have returned its batch.
    """

    def __init__(self, generator, size: int, start: int = 0, depth: int = 1, threaded: bool | None = None):
        if depth < 1:
            raise ValueError(f"depth: expected >= 1, got {depth}")
        self.generator, self.size, self.next_index = generator, int(size), int(start)
        device = torch.device(getattr(generator, "device", "cpu"))
        if device.type == "cuda" and device.index is None:  # the caller's current device, not the worker's
            device = torch.device("cuda", torch.cuda.current_device())
        self.device = device
        self._thread = None
        if not (device.type == "cuda" if threaded is None else threaded):
            return
        self._stream = torch.cuda.Stream(device) if device.type == "cuda" else None
        self._queue = queue.Queue(maxsize=depth)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._work, args=(int(start),), name="repose-warp-batches",
                                        daemon=True)
        self._thread.start()

    def _work(self, index: int):
        if self._stream is not None:
            torch.cuda.set_device(self.device)
        while not self._stop.is_set():
            try:
                if self._stream is None:
                    batch, done = self.generator.batch(index, self.size), None
                else:
                    with torch.cuda.stream(self._stream):
                        batch = self.generator.batch(index, self.size)
                        done = torch.cuda.Event()
                        done.record(self._stream)
                item = (index, batch, done, None)
            except BaseException as exc:  # handed to the consumer, which raises it
                item = (index, None, None, exc)
            while not self._stop.is_set():
                try:
                    self._queue.put(item, timeout=0.1)
                    break
                except queue.Full:
                    continue
            if item[3] is not None:
                return
            index += 1

    def get(self, index: int):
        """The batch of step ``index`` (the index after the last one asked for), ready on the caller's stream."""
        if index != self.next_index:
            raise ValueError(f"BatchPrefetcher: asked for batch {index}, the next one is {self.next_index}")
        self.next_index += 1
        if self._thread is None:
            return self.generator.batch(index, self.size)
        while True:
            try:
                got, batch, done, exc = self._queue.get(timeout=1.0)
                break
            except queue.Empty:
                if not self._thread.is_alive():
                    raise RuntimeError("BatchPrefetcher: the worker thread stopped") from None
        if exc is not None:
            raise exc
        assert got == index, (got, index)
        if done is None:
            return batch
        stream = torch.cuda.current_stream(self.device)
        stream.wait_event(done)
        for field in dataclasses.fields(batch):
            value = getattr(batch, field.name)
            if isinstance(value, torch.Tensor) and value.is_cuda:
                value.record_stream(stream)
        return batch

    def close(self):
        """Stop the worker (a batch it is making is finished and dropped)."""
        if self._thread is not None:
            self._stop.set()
            self._thread.join()
            self._thread = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def make_prefetcher(generator, size: int, start: int = 0, mode: str = "thread"):
    """The training loop's batches of ``generator`` from index ``start``: ``mode`` "thread" (a
    :class:`BatchPrefetcher`: a worker thread on CUDA, in line on the CPU), "process" (a
    :class:`ProcessBatchPrefetcher`, on any device) or "none" (in line)."""
    if mode == "thread":
        return BatchPrefetcher(generator, size, start=start)
    if mode == "none":
        return BatchPrefetcher(generator, size, start=start, threaded=False)
    if mode == "process":
        return ProcessBatchPrefetcher(generator, size, start=start)
    raise ValueError(f"prefetch: expected one of {PREFETCH_MODES}, got {mode!r}")


def _tensor_fields(batch) -> list:
    return [f.name for f in dataclasses.fields(batch) if isinstance(getattr(batch, f.name), torch.Tensor)]


def _produce(generator, device, size, index, slots, ready, free, stop, release_handles):
    """The worker process: batches ``index, index + 1, ...`` written into ``slots`` shared slots (see
    :class:`ProcessBatchPrefetcher`). Messages on ``ready``: ("slots", buffers, ready-event handles) once, then
    ("batch", slot, index, batch class, host fields) per batch, or ("error", index, traceback) and the worker ends."""
    cuda = device.type == "cuda"
    buffers = events = None
    try:
        if cuda:  # the consumer's device, with its index
            torch.cuda.set_device(device)
            released = [torch.cuda.Event.from_ipc_handle(device, h) for h in release_handles]
        while not stop.is_set():
            batch = generator.batch(index, size)
            fields = _tensor_fields(batch)
            if buffers is None:  # the slots, shaped as the first batch, allocated here and shared once
                buffers = [{n: torch.empty_like(getattr(batch, n)) for n in fields} for _ in range(slots)]
                if not cuda:
                    for b in buffers:
                        for t in b.values():
                            t.share_memory_()
                events = [torch.cuda.Event(interprocess=True) for _ in range(slots)] if cuda else None
                ready.put(("slots", buffers, [e.ipc_handle() for e in events] if cuda else None))
            while True:  # a slot the consumer has handed back
                try:
                    slot = free.get(timeout=0.1)
                    break
                except queue.Empty:
                    if stop.is_set():
                        return
            if cuda:  # the consumer's copies out of the slot come first, on the GPU
                torch.cuda.current_stream().wait_event(released[slot])
            for n in fields:
                buffers[slot][n].copy_(getattr(batch, n))
            if cuda:
                events[slot].record()
            host = {f.name: getattr(batch, f.name) for f in dataclasses.fields(batch) if f.name not in fields}
            ready.put(("batch", slot, index, type(batch), host))
            index += 1
    except BaseException:  # handed to the consumer, which raises it
        ready.put(("error", index, traceback.format_exc()))
    finally:
        if cuda:
            torch.cuda.synchronize()
        stop.wait()  # the consumer holds the slots until it closes: they must outlive its references


class ProcessBatchPrefetcher:
    """Batches ``start, start + 1, ...`` of ``generator``, made ahead by a spawned worker process.

    Args:
        generator: a picklable generator with ``batch(index, size)`` returning a dataclass (a
            :class:`~repose_warp.data.synthetic.SyntheticGenerator`, pickled as its arguments: the worker builds
            its own device copies) and a ``device``.
        size: samples per batch; start: the first index :meth:`get` will be asked for.
        depth: batches made ahead (slots), >= 1.

    The worker writes each batch into one of ``depth + 1`` slots; :meth:`get` waits (on the GPU, through an
    interprocess CUDA event) for that slot, copies its tensors into new tensors of this process on the current
    stream, and hands the slot back. The batches equal the generator's own. The worker starts in a few seconds
    (a fresh interpreter imports torch and Warp); an exception in it is raised by :meth:`get` as a RuntimeError
    carrying its traceback. :meth:`close` (or the context manager) stops it.
    """

    def __init__(self, generator, size: int, start: int = 0, depth: int = 1):
        import torch.multiprocessing as multiprocessing  # torch's reductions: tensors shared, not copied

        if depth < 1:
            raise ValueError(f"depth: expected >= 1, got {depth}")
        self.size, self.next_index = int(size), int(start)
        device = torch.device(getattr(generator, "device", "cpu"))
        if device.type == "cuda" and device.index is None:
            device = torch.device("cuda", torch.cuda.current_device())
        self.device, self.cuda = device, device.type == "cuda"
        ctx = multiprocessing.get_context("spawn")  # a CUDA context cannot be forked
        slots = depth + 1
        self._ready, self._free, self._stop = ctx.Queue(), ctx.Queue(), ctx.Event()
        self._released = [torch.cuda.Event(interprocess=True) for _ in range(slots)] if self.cuda else None
        for slot in range(slots):
            self._free.put(slot)
        self._buffers = self._events = None
        self._process = ctx.Process(
            target=_produce, name="repose-warp-batches", daemon=True,
            args=(generator, self.device, self.size, self.next_index, slots, self._ready, self._free, self._stop,
                  [e.ipc_handle() for e in self._released] if self.cuda else None))
        self._process.start()

    def _message(self):
        while True:
            try:
                return self._ready.get(timeout=1.0)
            except queue.Empty:
                if not self._process.is_alive():
                    raise RuntimeError("ProcessBatchPrefetcher: the worker process stopped "
                                       f"(exit code {self._process.exitcode})") from None

    def get(self, index: int):
        """The batch of step ``index`` (the index after the last one asked for), ready on the caller's stream."""
        if index != self.next_index:
            raise ValueError(f"ProcessBatchPrefetcher: asked for batch {index}, the next one is {self.next_index}")
        if self._process is None:
            raise RuntimeError("ProcessBatchPrefetcher: closed")
        message = self._message()
        if message[0] == "slots":
            _, self._buffers, handles = message
            if self.cuda:
                self._events = [torch.cuda.Event.from_ipc_handle(self.device, h) for h in handles]
            message = self._message()
        if message[0] == "error":
            raise RuntimeError(f"ProcessBatchPrefetcher: the worker failed on batch {message[1]}:\n{message[2]}")
        _, slot, got, kind, host = message
        assert got == index, (got, index)
        self.next_index += 1
        stream = torch.cuda.current_stream(self.device) if self.cuda else None
        if self.cuda:
            stream.wait_event(self._events[slot])
        tensors = {n: t.clone() for n, t in self._buffers[slot].items()}
        if self.cuda:
            self._released[slot].record(stream)
        self._free.put(slot)
        return kind(**host, **tensors)

    def close(self):
        """Stop the worker (a batch it is making is finished and dropped)."""
        if self._process is None:
            return
        if self.cuda:
            torch.cuda.current_stream(self.device).synchronize()  # the last copies out of the slots are done
        self._buffers = self._events = None  # this process's references to the worker's memory, first
        self._stop.set()
        self._process.join(timeout=30)
        if self._process.is_alive():
            self._process.terminate()
        self._process = None
        for q in (self._ready, self._free):
            q.cancel_join_thread()
            q.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
