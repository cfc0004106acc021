"""The shared port reader: many pseudo-terminals read by one thread, faults reported per port."""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Iterator

import pytest
import serial
from polling import wait_for

from ahrs_mocap.server.links import transport
from ahrs_mocap.server.links.port_reader import PortReader, PortSilent
from ahrs_mocap.server.links.transport import NodeLink

pytestmark = pytest.mark.skipif(not hasattr(os, "openpty"), reason="needs pseudo-terminals")




class Pty:
    """A pseudo-terminal: ``master`` fd written by the test, ``port`` the pyserial side."""

    def __init__(self) -> None:
        self.master, slave = os.openpty()
        self.port = serial.serial_for_url(os.ttyname(slave), baudrate=115200, timeout=0)
        os.close(slave)
        self.received = bytearray()
        self.threads: set[int] = set()

    def receive(self, data: bytes, now: float) -> None:
        assert now <= time.monotonic()
        self.threads.add(threading.get_ident())
        self.received += data

    def close(self) -> None:
        self.port.close()
        if self.master >= 0:
            os.close(self.master)
            self.master = -1


@pytest.fixture()
def reader() -> Iterator[PortReader]:
    made = PortReader()
    yield made
    made.close()  # no reader thread outlives its test


@pytest.fixture()
def ptys() -> Iterator[list[Pty]]:
    made = [Pty() for _ in range(8)]
    yield made
    for pty in made:
        pty.close()


def test_every_port_is_read_on_one_thread(ptys: list[Pty], reader: PortReader) -> None:
    regs = [reader.register(p.port, receive=p.receive, expects_data=lambda: True,
                            silence_timeout_s=5.0) for p in ptys]
    for round_ in range(20):
        for i, pty in enumerate(ptys):
            os.write(pty.master, bytes([i, round_]) * 10)
    assert wait_for(lambda: all(len(p.received) == 400 for p in ptys))
    for i, pty in enumerate(ptys):
        assert bytes(pty.received) == b"".join(bytes([i, r]) * 10 for r in range(20))
    threads = set().union(*(p.threads for p in ptys))
    assert len(threads) == 1 and threading.get_ident() not in threads
    assert not any(r.failed for r in regs)
    for reg in regs:
        reader.unregister(reg)


def test_an_unregistered_port_is_no_longer_read(ptys: list[Pty], reader: PortReader) -> None:
    first, second = ptys[0], ptys[1]
    reg_first = reader.register(first.port, receive=first.receive, expects_data=lambda: True,
                                silence_timeout_s=5.0)
    reader.register(second.port, receive=second.receive, expects_data=lambda: True,
                    silence_timeout_s=5.0)
    os.write(first.master, b"abc")
    assert wait_for(lambda: first.received == b"abc")
    reader.unregister(reg_first)
    os.write(first.master, b"def")
    os.write(second.master, b"xyz")
    assert wait_for(lambda: second.received == b"xyz")
    time.sleep(0.1)
    assert first.received == b"abc"
    assert first.port.read(10) == b"def"  # still in the port, for whoever reads it next


def test_a_vanished_device_fails_only_its_registration(ptys: list[Pty], reader: PortReader) -> None:
    gone, other = ptys[0], ptys[1]
    reg_gone = reader.register(gone.port, receive=gone.receive, expects_data=lambda: True,
                               silence_timeout_s=5.0)
    reg_other = reader.register(other.port, receive=other.receive, expects_data=lambda: True,
                                silence_timeout_s=5.0)
    os.close(gone.master)  # the node's side hangs up: EIO / end of file on ours
    gone.master = -1
    assert reg_gone.wait(5.0)
    assert isinstance(reg_gone.error, (OSError, serial.SerialException))
    os.write(other.master, b"still here")
    assert wait_for(lambda: other.received == b"still here")
    assert not reg_other.failed


def test_silence_fails_a_port_only_while_data_is_expected(
        ptys: list[Pty], reader: PortReader) -> None:
    streaming, idle = ptys[0], ptys[1]
    reg_streaming = reader.register(streaming.port, receive=streaming.receive,
                                    expects_data=lambda: True, silence_timeout_s=0.3)
    reg_idle = reader.register(idle.port, receive=idle.receive, expects_data=lambda: False,
                               silence_timeout_s=0.3)
    started = time.monotonic()
    assert reg_streaming.wait(5.0)
    assert isinstance(reg_streaming.error, PortSilent)
    assert time.monotonic() - started >= 0.25
    time.sleep(0.5)
    assert not reg_idle.failed


def test_a_failing_callback_fails_its_port_and_the_others_carry_on(
        ptys: list[Pty], reader: PortReader) -> None:
    bad, good = ptys[0], ptys[1]

    def explode(data: bytes, now: float) -> None:
        raise ValueError("parser bug")

    reg_bad = reader.register(bad.port, receive=explode, expects_data=lambda: True,
                              silence_timeout_s=5.0)
    reader.register(good.port, receive=good.receive, expects_data=lambda: True,
                    silence_timeout_s=5.0)
    os.write(bad.master, b"boom")
    assert reg_bad.wait(5.0) and isinstance(reg_bad.error, ValueError)
    os.write(good.master, b"fine")
    assert wait_for(lambda: good.received == b"fine")


def test_close_stops_the_thread_and_a_new_registration_starts_another(ptys: list[Pty]) -> None:
    reader = PortReader(name="port-reader-close-test")

    def running() -> list[threading.Thread]:
        return [t for t in threading.enumerate() if t.name == "port-reader-close-test"]

    first = ptys[0]
    reg = reader.register(first.port, receive=first.receive, expects_data=lambda: True,
                          silence_timeout_s=5.0)
    assert len(running()) == 1
    reader.close()
    assert running() == [] and reg.failed and reg.error is None  # dropped, no fault
    os.write(first.master, b"after close")
    time.sleep(0.1)
    assert first.received == b""  # a closed reader reads nothing
    again = reader.register(first.port, receive=first.receive, expects_data=lambda: True,
                            silence_timeout_s=5.0)
    assert wait_for(lambda: first.received == b"after close")
    assert len(running()) == 1
    reader.unregister(again)
    reader.close()
    assert running() == []


def _link_threads(name: str) -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name == f"node-link-{name}" and t.is_alive()]


@pytest.mark.parametrize("how", ["stop", "vanish"])
def test_a_link_on_the_reader_sleeps_until_stopped_or_failed(
        how: str, reader: PortReader, monkeypatch: pytest.MonkeyPatch) -> None:
    """The link's thread has no timer to wake on (transport.STOP_CHECK_S made a minute
    here): stop() and a failed port wake it at once."""
    monkeypatch.setattr(transport, "STOP_CHECK_S", 60.0)
    master, slave = os.openpty()
    name = f"sleeper-{how}"
    link = NodeLink(name=name, url=os.ttyname(slave), port_reader=reader,
                    identify_on_connect=False, silence_timeout_s=30.0,
                    reconnect_backoff_s=(0.1, 0.2))
    try:
        link.start()
        assert wait_for(lambda: link.connected, timeout_s=10.0)
        assert len(_link_threads(name)) == 1
        if how == "stop":
            link.stop(timeout_s=10.0)
            assert _link_threads(name) == []
        else:  # the device goes away: its registration fails, the link notices
            os.close(slave)
            os.close(master)
            slave = master = -1
            assert wait_for(lambda: not link.connected and link.last_error, timeout_s=10.0)
    finally:
        link.stop(timeout_s=10.0)
        for fd in (master, slave):
            if fd >= 0:
                os.close(fd)
