"""Choosing the scan and odometry topics of a bag / MCAP file (shared by both ROS readers).

Rule: an explicit ``scan_topic`` / ``odom_topic`` must exist with the right type; otherwise the
single topic of the type is taken. Two or more candidates without an explicit choice, or a
missing topic, is an error listing the candidates. Odometry comes from a ``nav_msgs/Odometry``
topic; when there is none, from ``odom -> base_link`` transforms on ``/tf``; when there is no
``/tf`` either, the log has no odometry (``metadata().anomalies`` says so; a scan matcher can
still provide it).
"""
from __future__ import annotations

from dataclasses import dataclass

from .errors import FormatError
from .ros_messages import ODOM_TYPES, SCAN_TYPES, TF_TYPES


def normalise_type(msgtype: str) -> str:
    """'sensor_msgs/LaserScan' (ROS 1 / MCAP schema name) -> 'sensor_msgs/msg/LaserScan'."""
    parts = msgtype.split('/')
    if len(parts) == 2:
        return f'{parts[0]}/msg/{parts[1]}'
    return msgtype


@dataclass
class TopicChoice:
    scan: str
    odom: str | None          # Odometry topic, or the TF topic when odom_kind == 'tf'
    odom_kind: str | None     # 'odom' | 'tf' | None
    tf_static: list[str]


def _listing(names: list[str]) -> str:
    return ', '.join(f"'{t}'" for t in sorted(names)) or 'none'


def choose_topics(path: str, topics: dict[str, str], scan_topic: str | None,
                  odom_topic: str | None) -> TopicChoice:
    """Pick the topics (module docstring). ``topics`` maps topic -> normalised message type."""
    scans = [t for t, ty in topics.items() if ty in SCAN_TYPES]
    odoms = [t for t, ty in topics.items() if ty in ODOM_TYPES]
    tfs = [t for t, ty in topics.items() if ty in TF_TYPES]
    all_listing = ', '.join(f"'{t}' ({ty})" for t, ty in sorted(topics.items())) or 'none'
    if scan_topic is not None:
        if scan_topic not in scans:
            raise FormatError(f"{path}: no topic '{scan_topic}'; LaserScan topics: {_listing(scans)}"
                              if scan_topic not in topics else
                              f"{path}: topic '{scan_topic}' is {topics[scan_topic]}, not a LaserScan; "
                              f"LaserScan topics: {_listing(scans)}", path=path)
        scan = scan_topic
    elif len(scans) == 1:
        scan = scans[0]
    elif not scans:
        raise FormatError(f'{path}: no sensor_msgs/LaserScan topic; topics: {all_listing}', path=path)
    else:
        raise FormatError(f'{path}: {len(scans)} LaserScan topics, choose one with scan_topic: '
                          f'{_listing(scans)}', path=path)
    static = [t for t in tfs if t.endswith('tf_static')]
    dynamic = [t for t in tfs if not t.endswith('tf_static')]
    if odom_topic is not None:
        if odom_topic in odoms:
            return TopicChoice(scan, odom_topic, 'odom', static)
        if odom_topic in dynamic:
            return TopicChoice(scan, odom_topic, 'tf', static)
        raise FormatError(f"{path}: no topic '{odom_topic}'; Odometry topics: {_listing(odoms)}"
                          + (f'; TF topics: {_listing(dynamic)}' if dynamic else ''), path=path)
    if len(odoms) == 1:
        return TopicChoice(scan, odoms[0], 'odom', static)
    if len(odoms) > 1:
        raise FormatError(f'{path}: {len(odoms)} Odometry topics, choose one with odom_topic: '
                          f'{_listing(odoms)}', path=path)
    if len(dynamic) == 1:
        return TopicChoice(scan, dynamic[0], 'tf', static)
    if len(dynamic) > 1:
        raise FormatError(f'{path}: no Odometry topic and {len(dynamic)} TF topics, choose one with '
                          f'odom_topic: {_listing(dynamic)}', path=path)
    return TopicChoice(scan, None, None, static)
