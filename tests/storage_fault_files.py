"""CSV files of a take on a failing disk, opened in the take's writer process
(:data:`server.record_writer.CsvOpener`; module-level, so they pickle by name)."""

from __future__ import annotations

import errno
import time
from pathlib import Path

from ahrs_mocap.server.record_writer import CsvFile, open_for_append


class FillingFile:
    """The CSV of a take on a disk with ``room`` bytes left: the write that does not fit
    writes what fits (a partial last line, as a real disk) and fails with ENOSPC."""

    def __init__(self, real: CsvFile, room: int) -> None:
        self.real, self.room = real, room

    def write(self, text: str) -> int:
        data = text.encode()
        if len(data) > self.room:
            self.real.write(text[: self.room])
            self.room = 0
            raise OSError(errno.ENOSPC, "No space left on device")
        self.room -= len(data)
        return self.real.write(text)

    def flush(self) -> None:
        self.real.flush()

    def close(self) -> None:
        self.real.close()


class StuckFile(FillingFile):
    """A disk that stopped answering: every write waits until ``release`` exists."""

    def __init__(self, real: CsvFile, release: Path) -> None:
        super().__init__(real, room=10**9)
        self.release = release

    def write(self, text: str) -> int:
        deadline = time.monotonic() + 30.0
        while not self.release.exists() and time.monotonic() < deadline:
            time.sleep(0.01)
        return super().write(text)


def filling(path: Path, *, room: int) -> CsvFile:
    return FillingFile(open_for_append(path), room)


def stuck(path: Path, *, release: Path) -> CsvFile:
    return StuckFile(open_for_append(path), release)


def refusing(path: Path) -> CsvFile:
    """A disk that is full by the time the writer process opens the CSV."""
    raise OSError(errno.ENOSPC, "No space left on device", str(path))
