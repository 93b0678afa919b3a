"""The LogReader / LogWriter protocols every format implements (CONVENTIONS §6)."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Protocol, Union

from stsoslam_offline.types import OdometryPose, Scan

Record = Union[Scan, OdometryPose]


@dataclass
class SkippedRecord:
    """A bad record skipped under ``lenient=True``: where it was and why."""
    where: str      # 'file:line' or 'file: topic '/scan' message #57'
    reason: str


@dataclass
class LogMetadata:
    """What ``info`` reports and ``run.json`` records about an input log."""
    path: str
    format: str
    scan_topic: str | None = None
    odom_topic: str | None = None
    topics: dict[str, str] = field(default_factory=dict)   # topic -> message type
    scans: int = 0
    odometry: int = 0
    start_s: float | None = None
    end_s: float | None = None
    duration_s: float = 0.0
    fov_deg: float | None = None
    angular_resolution_deg: float | None = None
    beams: int | None = None
    min_range_m: float | None = None
    max_range_m: float | None = None
    path_length_m: float = 0.0
    reordered: int = 0                       # records the reader moved to restore time order
    skipped: list[SkippedRecord] = field(default_factory=list)   # the first ~20 skipped records
    skipped_total: int = 0                   # how many records were skipped in all (lenient)
    backward_pairs: int = 0                  # consecutive scan pairs going back in time in file order
    extra: dict = field(default_factory=dict)  # format-specific facts (ignored record types, ...)
    anomalies: list[str] = field(default_factory=list)      # time jumps, odometry gaps, missing TF
    size_bytes: int = 0


class LogReader(Protocol):
    """A context manager over one log. ``scans()``/``odometry()``/``records()`` are generators
    in time order; memory stays flat whatever the log's length."""

    path: Path

    def __enter__(self) -> 'LogReader': ...
    def __exit__(self, *exc: object) -> None: ...
    def scans(self) -> Iterator[Scan]: ...
    def odometry(self) -> Iterator[OdometryPose]: ...
    def records(self) -> Iterator[Record]: ...
    def metadata(self) -> LogMetadata: ...


class LogWriter(Protocol):
    """Writes records in the order given; the file appears under its final name only on close."""

    def __enter__(self) -> 'LogWriter': ...
    def __exit__(self, *exc: object) -> None: ...
    def write(self, record: Record) -> None: ...
