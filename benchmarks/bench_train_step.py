"""Where a training step's time goes, and what a step costs in a steady stream.

Two measurements, both after ``--warmup`` steps:

* **parts** (per step, medians over ``--repeats`` steps): synthetic batch, forward (U-Net, and for the refine
  stage the unrolled LM and the loss), backward, optimiser step. On CUDA each part is bracketed by CUDA events
  recorded on the stream, with no synchronisation inside the step; on the CPU by the host clock. On CUDA the
  host clock is read at the same marks: the host's time to issue each part (it waits for the GPU only where a
  part synchronises, or where the launch queue is full).
* **stream**: ``--repeats`` steps back to back, timed by one pair of CUDA events around all of them (host clock on
  the CPU): the time a step adds to a training run, with host and device work overlapping as they do in
  ``repose-warp train``. The host's time to issue them is given too: where it is close to the stream time the
  step is bound by the host (Python, torch dispatch, launches), not by the GPU.
* ``--profile``: one more step under ``torch.profiler``, each part in its own window closed by a synchronisation:
  per part its wall time, the GPU's busy time (every kernel, Warp's included), the launches and torch operators,
  and the kernels with the most GPU time. A part whose GPU time is far below its wall time is bound by the host.

Example: ``python benchmarks/bench_train_step.py --device cuda --batch-size 16 --stage refine --json step.json``
"""

import argparse
import json
import logging
import statistics
import sys
import time

import torch

from repose_warp import training as T
from repose_warp.files import atomic_write_bytes
from repose_warp.training.prefetch import make_prefetcher


class Clock:
    """Marks on the device's stream (CUDA events) or the host clock (CPU); read after one synchronisation."""

    def __init__(self, device):
        self.cuda = torch.device(device).type == "cuda"
        self.marks, self.host = [], []

    def mark(self):
        if self.cuda:
            e = torch.cuda.Event(enable_timing=True)
            e.record()
            self.marks.append(e)
        else:
            self.marks.append(time.perf_counter())
        self.host.append(time.perf_counter())

    def host_intervals_ms(self):
        return [1e3 * (b - a) for a, b in zip(self.host, self.host[1:])]

    def intervals_ms(self):
        if self.cuda:
            torch.cuda.synchronize()
            return [a.elapsed_time(b) for a, b in zip(self.marks, self.marks[1:])]
        return [1e3 * (b - a) for a, b in zip(self.marks, self.marks[1:])]


def one_step(model, stepper, batches, cfg, stage, index, clock=None):
    """One training step as ``repose-warp train`` runs it (batch from the prefetcher, loss, backward, clipped
    and guarded Adam step by ``stepper``, a :class:`~repose_warp.training.OptimizerStep`)."""
    mark = clock.mark if clock else (lambda: None)
    mark()
    batch = batches.get(index)
    mark()
    loss, _ = T.stage_loss(model, batch, cfg, stage)
    mark()
    stepper.zero_grad()
    loss.backward()
    mark()
    stepper.step()
    mark()


def profile_step(model, stepper, batches, cfg, stage, index, top=12) -> dict:
    """One step, each part profiled in its own window (see the module docstring); returns
    ``{part: {"wall_ms", "gpu_total_us", "gpu_launches", "launch_calls", "torch_op_calls", "gpu", ...}}``."""
    from repose_warp.bench import profile_window

    cuda = torch.device(cfg.device).type == "cuda"
    state = {}

    def data():
        state["batch"] = batches.get(index)

    def forward():
        state["loss"] = T.stage_loss(model, state["batch"], cfg, stage)[0]

    def backward():
        stepper.zero_grad()
        state["loss"].backward()

    def optimizer():
        stepper.step()

    out = {}
    parts = (("data", data), ("forward", forward), ("backward", backward), ("optimizer", optimizer))
    out = {name: profile_window(fn, cuda, top) for name, fn in parts}
    return out


def print_step_profile(prof: dict) -> None:
    """Markdown tables of :func:`profile_step`'s result, through logging."""
    lines = ["| part | wall ms (profiled) | GPU busy ms | kernels/copies | launch calls | torch op events (nested ones included) |",
             "| --- | --- | --- | --- | --- | --- |"]
    for name, p in prof.items():
        lines.append(f"| {name} | {p['wall_ms']:.2f} | {p['gpu_total_us'] / 1e3:.2f} | {p['gpu_launches']} | "
                     f"{p['launch_calls']} | {p['torch_op_calls']} |")
    for name, p in prof.items():
        if p["gpu"]:
            lines += ["", f"{name}: the kernels with the most GPU time", "| kernel | calls | total us |",
                      "| --- | --- | --- |"] + [f"| {r[0]} | {r[1]} | {r[2]:.1f} |" for r in p["gpu"]]
        lines += ["", f"{name}: the torch operators with the most host time", "| operator | calls | total us |",
                  "| --- | --- | --- |"] + [f"| {r[0]} | {r[1]} | {r[2]:.1f} |" for r in p["torch_ops"][:8]]
    logging.info("%s", "\n".join(lines))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--objects", nargs="+", default=["ape"])
    ap.add_argument("--data", default="", help="LineMOD models folder (default: the shared data)")
    ap.add_argument("--background", default="", help="a real frame for background crops")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--crop", type=int, default=256)
    ap.add_argument("--width", type=int, default=64)
    ap.add_argument("--iterations", type=int, default=5)
    ap.add_argument("--stage", default="refine", choices=["features", "refine"])
    ap.add_argument("--amp", action=argparse.BooleanOptionalAction, default=True,
                    help="bf16 autocast + channels-last U-Net on CUDA")
    ap.add_argument("--unet-graph", action="store_true",
                    help="the U-Net's forward and backward as CUDA graphs (repose-warp train --unet-graph)")
    ap.add_argument("--lm-graph", action="store_true",
                    help="the differentiable LM and its backward as CUDA graphs (repose-warp train --lm-graph)")
    ap.add_argument("--optimizer-graph", action="store_true",
                    help="the optimiser's step as one CUDA graph (repose-warp train --optimizer-graph)")
    ap.add_argument("--prefetch", action=argparse.BooleanOptionalAction, default=True,
                    help="make the next batch on a side stream during the step, as repose-warp train does on CUDA")
    ap.add_argument("--loss-points", type=int, default=T.TrainConfig.loss_points,
                    help="model points per object in L_ADD(-S) (repose-warp train --loss-points; 0: every vertex)")
    ap.add_argument("--balanced-batches", action="store_true",
                    help="every batch holds the objects in one fixed order (repose-warp train --balanced-batches)")
    ap.add_argument("--prefetch-process", action="store_true",
                    help="make the batches in a worker process instead of a thread "
                         "(repose-warp train --prefetch-process)")
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--json", help="write the results (milliseconds) to this file")
    ap.add_argument("--profile", action="store_true",
                    help="also profile one step, part by part (torch.profiler; GPU busy time against wall time)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    cfg = T.TrainConfig(objects=args.objects, data=args.data, background=args.background, device=args.device,
                        batch_size=args.batch_size, crop=args.crop, width=args.width, iterations=args.iterations,
                        eval_samples=0, amp=args.amp, stage=args.stage,
                        unet_graph=args.unet_graph, lm_graph=args.lm_graph, optimizer_graph=args.optimizer_graph,
                        balanced_batches=args.balanced_batches, loss_points=args.loss_points,
                        prefetch=args.prefetch, prefetch_process=args.prefetch_process)
    start = time.perf_counter()
    model, gen, _ = T.build(cfg)
    # consecutive batch indices from 0: warm-up, parts, stream, profile
    batches = make_prefetcher(gen, cfg.batch_size, mode=cfg.prefetch_mode())
    counter = iter(range(1 << 30))
    model.train()
    opt = T.make_optimizer(model, cfg.lr, args.device)
    stepper = T.OptimizerStep(model, opt, graph=args.optimizer_graph)
    logging.info("built the model and the batch generator in %.1f s", time.perf_counter() - start)
    for i in range(args.warmup):  # the first steps compile Warp's modules and capture any graphs: say how long
        start = time.perf_counter()
        one_step(model, stepper, batches, cfg, args.stage, next(counter))
        if torch.device(args.device).type == "cuda":
            torch.cuda.synchronize()
        logging.info("warm-up step %d/%d: %.2f s", i + 1, args.warmup, time.perf_counter() - start)
    parts = {"data": [], "forward": [], "backward": [], "optimizer": [], "step": []}
    host = {k: [] for k in parts}
    for i in range(args.repeats):
        clock = Clock(args.device)
        one_step(model, stepper, batches, cfg, args.stage, next(counter), clock)
        host_times = clock.host_intervals_ms()
        times = clock.intervals_ms()
        for key, value, h in zip(parts, times + [sum(times)], host_times + [sum(host_times)]):
            parts[key].append(value)
            host[key].append(h)
    medians = {k: statistics.median(v) for k, v in parts.items()}
    host_medians = {k: statistics.median(v) for k, v in host.items()}
    clock = Clock(args.device)
    clock.mark()
    for i in range(args.repeats):
        one_step(model, stepper, batches, cfg, args.stage, next(counter))
    clock.mark()
    host_stream_ms = clock.host_intervals_ms()[0] / args.repeats
    stream_ms = clock.intervals_ms()[0] / args.repeats
    card = torch.cuda.get_device_name() if clock.cuda else "cpu"
    logging.info("%s, stage %s, batch %d, crop %d, %d iterations, amp %s, U-Net graph %s, LM graph %s, optimiser "
                 "graph %s (%d captured), prefetch %s%s", card, args.stage, args.batch_size, args.crop, args.iterations,
                 args.amp, args.unet_graph, args.lm_graph, args.optimizer_graph, stepper.captures, args.prefetch,
                 " (process)" if cfg.prefetch_mode() == "process" else "")
    logging.info("| part | median ms | host ms (issue) |\n| --- | --- | --- |\n%s",
                 "\n".join(f"| {k} | {v:.2f} | {host_medians[k]:.2f} |" for k, v in medians.items()))
    logging.info("stream: %.2f ms a step (%d steps back to back) -> %.1f steps/s, %.0f samples/s; the host issued "
                 "them in %.2f ms a step", stream_ms, args.repeats, 1e3 / stream_ms, 1e3 * args.batch_size / stream_ms,
                 host_stream_ms)
    result = {"card": card, "args": vars(args), "median_ms": medians, "host_median_ms": host_medians,
              "stream_ms": stream_ms, "host_stream_ms": host_stream_ms,
              "optimizer_graph_captures": stepper.captures}
    if args.profile:
        result["profile"] = profile_step(model, stepper, batches, cfg, args.stage, next(counter))
        print_step_profile(result["profile"])
    batches.close()
    if args.json:
        atomic_write_bytes(args.json, json.dumps(result, indent=1).encode(), overwrite=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
