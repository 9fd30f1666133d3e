"""TensorBoard event records checksummed in C instead of pure Python: the same bytes, written faster.

Without TensorFlow, TensorBoard 2.x frames every event record with a pure-Python CRC-32C
(`tensorboard.compat.tensorflow_stub.pywrap_tensorflow.masked_crc32c`): tens of µs per scalar
record and ~0.14 s per 470 KiB eval PNG on one CPU core, run in its writer thread holding the GIL,
behind a queue of 10 records that the training loop blocks on when full
(benchmarks/bench_writer.py measures it). `install_fast_crc` points TensorBoard's record writer
at google-crc32c's C implementation, which gives the same masked value, so the event files are
byte-identical; `tensorboard_queue` gives nerfstudio's SummaryWriter more room.
"""

from __future__ import annotations

import contextlib
import functools
from typing import Callable, Iterator, Optional

from tensorboard.compat.tensorflow_stub import pywrap_tensorflow
from tensorboard.summary.writer import record_writer

try:
    import google_crc32c
except ImportError:  # an optional speed-up: TensorBoard's own checksum still works
    google_crc32c = None

_MASK = 0xFFFFFFFF
_MASK_DELTA = 0xA282EAD8  # TFRecord's mask constant
# records TensorBoard may hold before a put() waits (a scalar's is ~100 B, an eval image's ~0.5 MiB)
TB_MAX_QUEUE = 1000

# TensorBoard's own function, what `uninstall_fast_crc` puts back
_STOCK: Callable[[bytes], int] = pywrap_tensorflow.masked_crc32c


def masked_crc32c_fast(data: bytes) -> int:
    """TFRecord's masked CRC-32C of `data` (rotate right by 15, add the mask constant, mod 2^32),
    the value TensorBoard's `masked_crc32c` returns, with the CRC computed by google-crc32c in C."""
    crc = google_crc32c.value(bytes(data))
    return ((((crc >> 15) | (crc << 17)) & _MASK) + _MASK_DELTA) & _MASK


def fast_crc_available() -> bool:
    """Whether google-crc32c is importable with its C implementation (its Python fallback is no faster)."""
    return google_crc32c is not None and getattr(google_crc32c, "implementation", None) == "c"


def install_fast_crc() -> bool:
    """Make TensorBoard's record writer checksum with `masked_crc32c_fast` (idempotent; every open
    writer picks it up, since the writer looks the name up per record). Returns whether the fast
    checksum is in place; without google-crc32c's C implementation nothing changes."""
    if not fast_crc_available():
        return False
    record_writer.masked_crc32c = masked_crc32c_fast
    return True


def uninstall_fast_crc() -> None:
    """Put TensorBoard's own pure-Python checksum back."""
    record_writer.masked_crc32c = _STOCK


def active_crc() -> Optional[str]:
    """'fast' or 'stock': which checksum TensorBoard's record writer uses now (None: neither, patched elsewhere)."""
    fn = record_writer.masked_crc32c
    return "fast" if fn is masked_crc32c_fast else "stock" if fn is _STOCK else None


@contextlib.contextmanager
def tensorboard_queue(max_queue: int = TB_MAX_QUEUE) -> Iterator[None]:
    """Inside: nerfstudio's TensorboardWriter builds its SummaryWriter with `max_queue` records of
    room (torch's default 10), through SummaryWriter's own argument; the same records in the same
    order, but a training thread that out-runs TensorBoard's writer thread does not wait on it."""
    from nerfstudio.configs import base_config  # noqa: F401  (nerfstudio.utils.writer imported first is a cycle)
    from nerfstudio.utils import writer as ns_writer

    build = ns_writer.SummaryWriter
    ns_writer.SummaryWriter = functools.partial(build, max_queue=max_queue)
    try:
        yield
    finally:
        ns_writer.SummaryWriter = build
