"""What nerfstudio's event writer costs a training step (CPU): its real `writer` module and a
TensorboardWriter into a temp dir, fed the event stream nerfstudio's trainer makes.

    python benchmarks/bench_writer.py --work-ms 0   # the writer alone; N = 6 (splatfacto-like), 16 (stars-gs-like)
    python benchmarks/bench_writer.py --entries 6,16 --steps 1000 --work-ms 20 --variants stock:10,fast:1000
    python benchmarks/bench_writer.py --device cuda --gpu-ms 30 --work-ms 20   # on a GPU: a GPU-bound step

Per step, as `nerfstudio.engine.trainer.Trainer.train` does: the put_time events (Train Iter,
ETA, Train Rays / Sec); every 10th step Train Loss, a loss dict and a metrics dict of N entries in
all (0-dim torch tensors, as the model returns them) and GPU Memory; every 100th step the eval
image's put_time, its metrics dict and one 960x360x3 float image (put_image); then
write_out_storage. Inside each step the main thread does WORK_MS of pure-Python work (held GIL,
like the step's kernel launches; 0: the writer alone).

Columns, ms per step (median of REPEAT replays, the rows run round robin): main = put_* +
write_out_storage on the main thread; non-image = main less its image steps; blocked = of main,
time in put() on TensorBoard's queue (MAX_QUEUE records; waiting while it is full, and for the
GIL after); image = main's share on the image steps (PNG encoding, and puts behind the image's
record); flush = the final drain of the queue, spread over the steps; total = the loop's wall per
step, flush included, less the step's own work as timed in the loop (so GIL the writer thread took
from the work is not in it: "bg cpu" bounds that). The writer thread: bg cpu = its CPU time in
RecordWriter.write; crc = the masked CRC-32C of the records it wrote, re-timed afterwards on the
same bytes with the variant's function (crc(pure): TensorBoard's). full/log = puts that found the
queue full, per logged step; rec/step = event records per step.

With --device cuda the loss values are computed on the GPU each logged step, after --gpu-ms of
queued GPU work (torch.cuda._sleep): nerfstudio's float() of each value then waits for the GPU,
and "main" shows how much of a GPU-bound step's wait lands in the writer.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import math
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Dict, List

import torch

from nerfstudio.configs.base_config import LoggingConfig, LocalWriterConfig
from nerfstudio.utils import writer
from nerfstudio.utils.writer import EventName, TimeWriter

from stars_gs_ns.training import fast_events

LOG_EVERY, IMAGE_EVERY = 10, 100
RAYS = 480 * 360


def spin(iterations: int) -> None:
    """Pure-Python work holding the GIL (a stand-in for the step's host work)."""
    x = 0
    for i in range(iterations):
        x += i & 7


def calibrate(work_ms: float) -> int:
    """Iterations of `spin` that take `work_ms` alone."""
    if work_ms <= 0:
        return 0
    n = 200_000
    while True:
        t0 = time.perf_counter()
        spin(n)
        dt = time.perf_counter() - t0
        if dt > 0.05:
            return int(n * work_ms / 1000 / dt)
        n *= 2


def eval_image(seed: int = 0) -> torch.Tensor:
    """A 360x960x3 float image that PNG-encodes to about the size of a rendered eval pair (~470 KiB):
    smooth shading plus a little noise."""
    g = torch.Generator().manual_seed(seed)
    y, x = torch.meshgrid(torch.linspace(0, 1, 360), torch.linspace(0, 1, 960), indexing="ij")
    base = torch.stack((x, y, 0.5 * (x + y)), -1) * 0.8 + 0.1
    return (base + 0.008 * torch.randn(base.shape, generator=g)).clamp(0, 1)  # ~465 KiB


def scalar_dicts(values: torch.Tensor) -> tuple:
    """A loss dict and a metrics dict with len(values) entries in all (0-dim tensors, as the model's,
    on the values' device)."""
    n = values.shape[0]
    n_loss = (n + 1) // 2
    loss = {f"loss_{i}": values[i].clone() for i in range(n_loss)}
    metrics = {f"metric_{i}": values[i].clone() for i in range(n_loss, n)}
    return loss, metrics


@contextlib.contextmanager
def quiet():
    """nerfstudio's writer set-up prints to the console: keep the table readable."""
    with contextlib.redirect_stdout(io.StringIO()):
        yield


def instrument(tb) -> Dict[str, float]:
    """Wrap the queue's put and the record writer's write of TensorBoard's async writer (instance
    attributes, this writer only): blocked time, full-queue puts, writer-thread CPU, the records."""
    async_writer = tb._get_file_writer().event_writer._async_writer
    q, rw = async_writer._byte_queue, async_writer._writer
    stats = {"put_s": 0.0, "full": 0, "bg_cpu_s": 0.0, "records": []}
    put, write = q.put, rw.write

    def timed_put(item, *a, **k):
        stats["full"] += q.full()
        t0 = time.perf_counter()
        try:
            return put(item, *a, **k)
        finally:
            stats["put_s"] += time.perf_counter() - t0

    def timed_write(data):
        t0 = time.thread_time()
        try:
            return write(data)
        finally:
            stats["bg_cpu_s"] += time.thread_time() - t0
            stats["records"].append(data)

    q.put, rw.write = timed_put, timed_write
    return stats


def crc_seconds(records: List[bytes], fn) -> float:
    """Time of `fn` over every record's header and payload, as RecordWriter.write checksums them."""
    t0 = time.perf_counter()
    for data in records:
        fn(len(data).to_bytes(8, "little"))
        fn(data)
    return time.perf_counter() - t0


def replay(n: int, steps: int, spin_n: int, gpu_cycles: int, device: str, crc: str = "stock",
           max_queue: int = 10) -> Dict[str, float]:
    """One replay of `steps` training steps, in ms per step (see the module docstring)."""
    if crc == "fast":
        if not fast_events.install_fast_crc():
            raise SystemExit("error: --variants fast needs google-crc32c with its C implementation")
    else:
        fast_events.uninstall_fast_crc()
    writer.EVENT_WRITERS.clear()
    writer.EVENT_STORAGE.clear()
    writer.GLOBAL_BUFFER.clear()
    log_dir = Path(tempfile.mkdtemp(prefix="bench_writer_"))
    with quiet(), fast_events.tensorboard_queue(max_queue):
        writer.setup_event_writer(False, True, False, log_dir=log_dir, experiment_name="bench")
        writer.setup_local_writer(LoggingConfig(local_writer=LocalWriterConfig(enable=False)), max_iter=steps)
    tb = writer.EVENT_WRITERS[0].tb_writer
    stats = instrument(tb)
    image = eval_image().to(device)
    pool = torch.rand(n, generator=torch.Generator().manual_seed(0)).to(device)
    main_s = image_s = work_s = 0.0
    sync(device)
    t_start = time.perf_counter()
    for step in range(steps):
        logged, image_step = step % LOG_EVERY == 0, step % IMAGE_EVERY == 0 and step > 0
        t0 = time.perf_counter()
        with TimeWriter(writer, EventName.ITER_TRAIN_TIME, step=step) as train_t:
            w0 = time.perf_counter()
            if gpu_cycles:
                torch.cuda._sleep(gpu_cycles)  # the step's kernels: the loss values come after them
            spin(spin_n)
            loss_dict, metrics_dict = scalar_dicts(pool * 1.0) if logged else ({}, {})
            w1 = time.perf_counter()
        if step > 1:
            writer.put_time(name=EventName.TRAIN_RAYS_PER_SEC, duration=RAYS / max(0.001, train_t.duration),
                            step=step, avg_over_steps=True)
        if logged:
            writer.put_scalar(name="Train Loss", scalar=sum(loss_dict.values()), step=step)
            writer.put_dict(name="Train Loss Dict", scalar_dict=loss_dict, step=step)
            writer.put_dict(name="Train Metrics Dict", scalar_dict=metrics_dict, step=step)
            writer.put_scalar(name="GPU Memory (MB)", scalar=1234.5, step=step)
        if image_step:
            writer.put_time(name=EventName.TEST_RAYS_PER_SEC, duration=RAYS / 0.01, step=step, avg_over_steps=True)
            writer.put_dict(name="Eval Images Metrics", scalar_dict={"psnr": 25.0, "ssim": 0.8, "lpips": 0.2,
                                                                     "num_rays": RAYS}, step=step)
            writer.put_image(name="Eval Images/img", image=image, step=step)
        writer.write_out_storage()
        dt = time.perf_counter() - t0 - (w1 - w0)
        work_s += w1 - w0
        main_s += dt
        image_s += dt if image_step else 0.0
    t_loop = time.perf_counter()
    tb.flush()
    sync(device)
    t_end = time.perf_counter()
    tb.close()
    records = stats["records"]
    pure = crc_seconds(records, fast_events._STOCK)
    used = pure if crc == "stock" else crc_seconds(records, fast_events.masked_crc32c_fast)
    ms = 1000.0 / steps
    return {"main": main_s * ms, "blocked": stats["put_s"] * ms, "image": image_s * ms,
            "flush": (t_end - t_loop) * ms, "total": (t_end - t_start - work_s) * ms, "bg_cpu": stats["bg_cpu_s"] * ms,
            "crc": used * ms, "crc_pure": pure * ms, "full": stats["full"] / math.ceil(steps / LOG_EVERY),
            "records": len(records) / steps}


def sync(device: str) -> None:
    """Wait for the GPU (no-op on the CPU)."""
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def gpu_sleep_cycles(ms: float) -> int:
    """torch.cuda._sleep cycles that keep the GPU busy for about `ms`."""
    if ms <= 0:
        return 0
    n = 10_000_000
    torch.cuda.synchronize()
    t0 = time.perf_counter()
    torch.cuda._sleep(n)
    torch.cuda.synchronize()
    return int(n * ms / 1000 / (time.perf_counter() - t0))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--entries", default="6,16", help="loss + metrics dict entries per logged step")
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--work-ms", type=float, default=10.0, help="the step's own host work (held GIL)")
    ap.add_argument("--variants", default="stock:10,fast:10,fast:1000",
                    help="CRC (stock|fast):max_queue, comma-separated")
    ap.add_argument("--repeat", type=int, default=5, help="replays per row (the median is shown)")
    ap.add_argument("--device", default="cpu", help="where the loss values live (cuda: float() syncs)")
    ap.add_argument("--gpu-ms", type=float, default=0.0,
                    help="with --device cuda: GPU work queued per step (more than --work-ms: a GPU-bound step)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    spin_n = calibrate(args.work_ms)
    cycles = gpu_sleep_cycles(args.gpu_ms) if args.device.startswith("cuda") else 0
    print(f"{args.steps} steps x{args.repeat}, work {args.work_ms} ms/step, "
          f"gpu {args.gpu_ms if cycles else 0} ms/step, "
          f"torch {torch.__version__}, protobuf {protobuf_impl()}, "
          f"google-crc32c {'C' if fast_events.fast_crc_available() else 'absent'}, device {args.device}")
    cols = ("main", "other", "blocked", "image", "flush", "total", "bg_cpu", "crc", "crc_pure", "full", "records")
    head = ("main", "non-image", "blocked", "image", "flush", "total", "bg cpu", "crc", "crc(pure)", "full/log",
            "rec/step")
    print(f"{'N':>3} {'crc:queue':<11}" + "".join(f"{h:>10}" for h in head))
    rows = [(int(n), v) for n in args.entries.split(",") for v in args.variants.split(",")]
    runs = {row: [] for row in rows}
    for _ in range(args.repeat):  # round robin: a drift of the machine's speed reaches every row alike
        for n, variant in rows:
            crc, _, q = variant.partition(":")
            r = replay(n, args.steps, spin_n, cycles, args.device, crc, int(q or 10))
            r["other"] = r["main"] - r["image"]
            runs[(n, variant)].append(r)
    for (n, variant), rs in runs.items():
        med = {c: statistics.median(r[c] for r in rs) for c in cols}
        print(f"{n:>3} {variant:<11}" + "".join(f"{med[c]:10.3f}" for c in cols), flush=True)
    fast_events.uninstall_fast_crc()
    return 0


def protobuf_impl() -> str:
    """protobuf's backend ('python' is the pure-Python one nerfstudio's protobuf<=3.20.3 pin gets on 3.11+)."""
    from google.protobuf.internal import api_implementation

    return api_implementation.Type()


if __name__ == "__main__":
    sys.exit(main())
