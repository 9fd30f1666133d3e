"""TensorBoard's event records through the C CRC-32C (training/fast_events.py) are the same bytes.

The fast masked CRC against TensorBoard's pure-Python one on random data; an event file written
through nerfstudio's writer module and TensorboardWriter with the swap (and the larger queue)
against one written without, byte for byte and read back through TensorBoard's CRC-checking
reader; the swap idempotent and undone; the trainer's set-up installing both.
"""

from __future__ import annotations

import functools
import os
import types
from pathlib import Path

import pytest
import torch
from nerfstudio.configs import base_config  # noqa: F401  (before nerfstudio.utils.writer: an import cycle)
from nerfstudio.engine.trainer import Trainer
from nerfstudio.utils import writer
from tensorboard.compat.tensorflow_stub import errors, pywrap_tensorflow
from tensorboard.summary.writer import event_file_writer, record_writer
from torch.utils import tensorboard as torch_tb
from torch.utils.tensorboard import SummaryWriter

from method_configs.stars_gs import stars_gs_trainer_config
from stars_gs_ns.training import fast_events
from stars_gs_ns.training.trainer import StarsTrainer

needs_c = pytest.mark.skipif(not fast_events.fast_crc_available(), reason="google-crc32c's C implementation absent")


@pytest.fixture
def restore_crc():
    """Whatever checksum the process had before the test, it has after."""
    before = record_writer.masked_crc32c
    yield
    record_writer.masked_crc32c = before


@needs_c
@pytest.mark.parametrize("length", [0, 1, 3, 8, 12, 47, 64, 255, 4096, 70_000])
def test_fast_masked_crc_is_tensorboards(length):
    data = os.urandom(length)
    assert fast_events.masked_crc32c_fast(data) == pywrap_tensorflow.masked_crc32c(data)


@needs_c
def test_fast_masked_crc_known_values():
    # the masked value wraps mod 2^32 (a rotated CRC near 2^32 plus the mask constant)
    for data in (b"", b"123456789", bytes(range(256)) * 3, b"\xff" * 17):
        assert fast_events.masked_crc32c_fast(data) == pywrap_tensorflow.masked_crc32c(data) < 2**32


def _write_events(log_dir: Path, monkeypatch) -> Path:
    """A training run's events through nerfstudio's writer module into `log_dir` with a fixed
    clock; returns the event file."""
    clock = types.SimpleNamespace(time=lambda: 1_700_000_000.0)  # wall times and the file name
    monkeypatch.setattr(torch_tb.writer, "time", clock)
    monkeypatch.setattr(event_file_writer, "time", clock)
    monkeypatch.setattr(writer, "EVENT_WRITERS", [])
    monkeypatch.setattr(writer, "EVENT_STORAGE", [])
    monkeypatch.setattr(writer, "GLOBAL_BUFFER", {})
    writer.setup_event_writer(False, True, False, log_dir=log_dir, experiment_name="t")
    writer.setup_local_writer(base_config.LoggingConfig(local_writer=base_config.LocalWriterConfig(enable=False)),
                              max_iter=30)
    g = torch.Generator().manual_seed(0)
    for step in range(30):
        writer.put_time(writer.EventName.ITER_TRAIN_TIME, 0.01 + step * 1e-4, step=step, update_eta=True)
        if step % 10 == 0:
            losses = {f"loss_{i}": torch.rand((), generator=g) for i in range(5)}
            writer.put_scalar("Train Loss", sum(losses.values()), step)
            writer.put_dict("Train Loss Dict", losses, step)
        if step == 20:  # a record over 64 KiB: noise does not compress
            writer.put_image("Eval Images/img", torch.rand(160, 160, 3, generator=g), step)
        writer.write_out_storage()
    (tb,) = [w.tb_writer for w in writer.EVENT_WRITERS if isinstance(w, writer.TensorboardWriter)]
    tb.flush()
    tb.close()
    (path,) = log_dir.glob("events.out.tfevents.*")
    return path


@needs_c
def test_event_file_is_byte_identical(tmp_path, monkeypatch, restore_crc):
    fast_events.uninstall_fast_crc()
    stock = _write_events(tmp_path / "stock", monkeypatch)
    assert fast_events.install_fast_crc()
    with fast_events.tensorboard_queue():
        fast = _write_events(tmp_path / "fast", monkeypatch)
    assert stock.read_bytes() == fast.read_bytes()
    # TensorBoard's reader checks every record's CRCs with its own function
    reader = pywrap_tensorflow.PyRecordReader_New(str(fast).encode())
    sizes = []
    while True:
        try:
            reader.GetNext()
        except errors.OutOfRangeError:
            break
        sizes.append(len(reader.record()))
    assert len(sizes) == 1 + 30 * 2 + 3 * 6 + 1  # file header, iteration time + ETA, losses, the image
    assert max(sizes) > 64 * 1024


def test_swap_is_idempotent_and_undone(restore_crc, monkeypatch):
    fast_events.uninstall_fast_crc()
    assert fast_events.active_crc() == "stock"
    if fast_events.fast_crc_available():
        assert fast_events.install_fast_crc() and fast_events.install_fast_crc()
        assert record_writer.masked_crc32c is fast_events.masked_crc32c_fast
        assert fast_events.active_crc() == "fast"
    fast_events.uninstall_fast_crc()
    fast_events.uninstall_fast_crc()
    assert record_writer.masked_crc32c is pywrap_tensorflow.masked_crc32c
    monkeypatch.setattr(fast_events, "google_crc32c", None)  # not installed: nothing changes
    assert not fast_events.install_fast_crc()
    assert fast_events.active_crc() == "stock"


def test_queue_is_larger_only_inside(tmp_path):
    with fast_events.tensorboard_queue(123):
        tb = writer.TensorboardWriter(log_dir=tmp_path).tb_writer
    assert writer.SummaryWriter is SummaryWriter
    assert tb._get_file_writer().event_writer._async_writer._byte_queue.maxsize == 123
    tb.close()


def test_trainer_setup_installs_both(monkeypatch, restore_crc):
    fast_events.uninstall_fast_crc()
    seen = {}

    def stock_setup(self, test_mode="val"):
        seen["builder"], seen["mode"] = writer.SummaryWriter, test_mode

    monkeypatch.setattr(Trainer, "setup", stock_setup)
    trainer = object.__new__(StarsTrainer)
    trainer.config = stars_gs_trainer_config()  # its model options are forwarded to the dataparser first
    StarsTrainer.setup(trainer, test_mode="test")
    assert seen["mode"] == "test"
    assert isinstance(seen["builder"], functools.partial)
    assert seen["builder"].keywords == {"max_queue": fast_events.TB_MAX_QUEUE}
    assert writer.SummaryWriter is SummaryWriter
    assert fast_events.active_crc() == ("fast" if fast_events.fast_crc_available() else "stock")
