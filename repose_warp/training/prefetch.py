"""Synthetic batches made ahead, on a CUDA side stream by a worker thread, while the current step runs.

A synthetic batch costs the host a few milliseconds of Python and torch dispatch (about 140 launches at batch 16)
and the GPU under one: made in line, it stalls the GPU once per step. :class:`BatchPrefetcher` makes the batches
of the next step indices in a background thread, on its own CUDA stream; :meth:`BatchPrefetcher.get` hands a batch
to the caller's stream (the stream waits for the batch's work, and the batch's tensors are marked as used there,
so that the caching allocator keeps them until that stream is done). The batches are the generator's own
(``SyntheticGenerator.batch(index, size)`` is a function of the index), so prefetching changes no sample. On the
CPU there is nothing to overlap: :meth:`~BatchPrefetcher.get` calls the generator in line.
"""

from __future__ import annotations

import dataclasses
import queue
import threading

import torch

__all__ = ["BatchPrefetcher"]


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
