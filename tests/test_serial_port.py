"""The bridge's port on a real pseudo-terminal: one read(2) of what is waiting; nothing waiting is not a hang-up."""

from __future__ import annotations

import os
import tty

import pytest
from tiltlink.drivers.serial_port import BridgePort

from tiltlink.errors import DriverError


def test_a_read_takes_what_is_waiting_and_a_closed_other_end_is_a_device_gone():
    master, slave = os.openpty()
    try:
        tty.setraw(slave)
        port = BridgePort(os.ttyname(slave), 115200)
        port.open()
        try:
            assert port.read_waiting() == b""  # nothing waiting (VMIN 0 reads as end of file): not an error
            assert not port.wait_readable(0.0)
            os.write(master, b"1,2,3\n" * 700)  # more than one tty buffer's worth is taken over reads
            got = b""
            while len(got) < 4200 and port.wait_readable(2.0):
                got += port.read_waiting()
            assert got == b"1,2,3\n" * 700
            assert port.read_waiting() == b""
            os.close(master)
            master = -1
            with pytest.raises(DriverError, match="device gone: Input/output error"):
                for _ in range(3):  # the hang-up reaches the slave at once; a read or two at most
                    port.read_waiting()
        finally:
            port.close()
    finally:
        os.close(slave)
        if master >= 0:
            os.close(master)
