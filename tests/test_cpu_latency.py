"""The PM QoS request (daemon/cpu_latency.py): held while open, released on close, and a refused
request is reported, never raised."""

import os
import struct

import pytest

from asfm.daemon.config import ConfigError, load_config
from asfm.daemon.cpu_latency import DEVICE, CpuLatencyRequest


def test_request_writes_the_value_and_holds_the_file_until_closed(tmp_path):
    dev = tmp_path / "cpu_dma_latency"
    dev.write_bytes(b"")
    req = CpuLatencyRequest(7, device=str(dev))
    assert req.open() and req.status == "held: ≤ 7 µs"
    assert struct.unpack("i", dev.read_bytes()) == (7,)
    fd = req._fd
    os.fstat(fd)  # still open: the kernel keeps the request while it is
    req.close()
    assert req.status == "off"
    with pytest.raises(OSError):
        os.fstat(fd)


def test_refused_request_is_reported_and_the_daemon_goes_on(tmp_path):
    req = CpuLatencyRequest(0, device=str(tmp_path / "missing" / "cpu_dma_latency"))
    assert req.open() is False
    assert req.status.startswith("not held: cannot open") and "missing" in req.status
    req.close()  # nothing to release, no error


def test_no_request_by_default():
    assert load_config(None).control.cpu_latency_us == -1
    req = CpuLatencyRequest(-1)
    assert req.open() is False and req.status == "off"


def test_bad_value_names_the_key(tmp_path):
    p = tmp_path / "asfm.toml"
    p.write_text("[control]\ncpu_latency_us = -5\n")
    with pytest.raises(ConfigError, match=r"control\.cpu_latency_us"):
        load_config(p)


@pytest.mark.skipif(not os.access(DEVICE, os.W_OK), reason=f"{DEVICE} not writable here")
def test_the_kernel_applies_the_request_while_it_is_held():
    def effective() -> int:
        fd = os.open(DEVICE, os.O_RDONLY)
        try:
            return struct.unpack("i", os.read(fd, 4))[0]
        finally:
            os.close(fd)

    before = effective()
    with CpuLatencyRequest(0) as req:
        assert req.status == "held: ≤ 0 µs"
        assert effective() == 0
    assert effective() == before
