"""DDS plumbing with ROS 2 conventions: one participant per process, ROS 2 topic names and QoS
profiles, freshness of subscribed streams, discovery checks (wrong type, QoS mismatch).

QoS (ROS 2's profiles, ``rmw_qos_profile_*``):

* control streams (the TOP's target pose and wrench) and sensor streams (wrench, pose,
  twist, ranges, camera): best effort, keep last 1, volatile: the newest sample replaces
  an unread one in the reader's cache (a latest-wins handoff done by the DDS receive
  thread; the control loop only takes what is there and never waits);
* the TOP state: reliable, keep last 1, transient local (a late subscriber gets the last
  state, like ROS 2 latched topics).

A best-effort reader matches reliable and best-effort writers; a reliable reader (a
controller with the default profile) does not match a best-effort writer: such a QoS
mismatch is reported (``incompatible_qos``), never silent.

Discovery on loopback without multicast: unless ``CYCLONEDDS_URI`` is set, the domain is
configured with :func:`cyclone_config` (the ``interface`` and unicast ``peers`` of the
settings, multicast off), which is what ``docs/ros2.md`` gives ROS 2 nodes as well.
"""

from __future__ import annotations

import os
import threading
import time
from dataclasses import dataclass, field
from typing import Any
from xml.sax.saxutils import quoteattr

from cyclonedds.builtin import BuiltinDataReader, BuiltinTopicDcpsPublication, BuiltinTopicDcpsSubscription
from cyclonedds.core import Policy, Qos
from cyclonedds.domain import Domain, DomainParticipant
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic

from mdteleop.ros2.config import Ros2Config
from mdteleop.ros2.msgs import ROS_TYPE

QOS_LATEST = Qos(Policy.Reliability.BestEffort, Policy.History.KeepLast(1), Policy.Durability.Volatile)
QOS_STATE = Qos(Policy.Reliability.Reliable(max_blocking_time=0), Policy.History.KeepLast(1),
                Policy.Durability.TransientLocal)

_POLICY_NAMES = {1: "user data", 2: "durability", 3: "presentation", 4: "deadline", 5: "latency budget",
                 6: "ownership", 7: "ownership strength", 8: "liveliness", 9: "time-based filter", 10: "partition",
                 11: "reliability", 12: "destination order", 13: "history", 14: "resource limits",
                 15: "entity factory", 16: "writer data lifecycle", 17: "reader data lifecycle", 18: "topic data",
                 19: "group data", 20: "transport priority", 21: "lifespan", 22: "durability service",
                 23: "property", 24: "type consistency", 25: "data representation"}


def dds_topic(ros_name: str) -> str:
    """The DDS topic of a ROS 2 topic name: ``/robot/wrench`` -> ``rt/robot/wrench``."""
    return "rt" + (ros_name if ros_name.startswith("/") else "/" + ros_name)


def cyclone_config(cfg: Ros2Config) -> str:
    """Cyclone DDS XML for the settings: the network interface, unicast peers, multicast on/off.
    A participant index is taken per process so that peers are found by unicast probing."""
    iface = f"<Interfaces><NetworkInterface address={quoteattr(cfg.interface)}/></Interfaces>" if cfg.interface else ""
    peers = "".join(f"<Peer address={quoteattr(p)}/>" for p in cfg.peers)
    return (
        '<CycloneDDS><Domain id="any"><General>'
        f"{iface}<AllowMulticast>{'true' if cfg.multicast else 'false'}</AllowMulticast>"
        "</General><Discovery><ParticipantIndex>auto</ParticipantIndex>"
        f"<MaxAutoParticipantIndex>60</MaxAutoParticipantIndex><Peers>{peers}</Peers>"
        "</Discovery></Domain></CycloneDDS>"
    )


_domains: dict[int, Domain] = {}
_domains_lock = threading.Lock()


def participant(cfg: Ros2Config) -> DomainParticipant:
    """A participant in ``cfg.domain_id``; the domain is configured once per process (from
    ``CYCLONEDDS_URI`` when set, else :func:`cyclone_config`)."""
    d = cfg.domain_id
    with _domains_lock:
        if d not in _domains and not os.environ.get("CYCLONEDDS_URI"):
            _domains[d] = Domain(d, cyclone_config(cfg))
    return DomainParticipant(d)


@dataclass
class Stream:
    """A subscribed stream: its reader, freshness limit [s] and the arrival time of its newest sample."""

    ros_name: str
    cls: type
    reader: DataReader
    limit_s: float
    last_rx_s: float = -1.0  # monotonic time of the newest sample (-1: none yet)
    count: int = 0

    def take(self, now_s: float) -> Any | None:
        """The newest unread sample or None (never waits)."""
        got = self.reader.take(1)
        if not got:
            return None
        self.last_rx_s = now_s
        self.count += 1
        return got[-1]

    def age_s(self, now_s: float) -> float:
        return float("inf") if self.last_rx_s < 0 else now_s - self.last_rx_s

    def matched(self) -> int:
        return self.reader.get_subscription_matched_status().current_count


@dataclass
class Node:
    """One participant with ROS 2 named readers and writers."""

    cfg: Ros2Config
    dp: DomainParticipant = field(init=False)
    streams: list[Stream] = field(default_factory=list, init=False)
    writers: dict[str, DataWriter] = field(default_factory=dict, init=False)
    _topics: dict[str, Topic] = field(default_factory=dict, init=False)
    _disc: tuple | None = field(default=None, init=False)
    _wrong: list[str] = field(default_factory=list, init=False)

    def __post_init__(self) -> None:
        self.dp = participant(self.cfg)

    def _topic(self, ros_name: str, cls: type) -> Topic:
        t = self._topics.get(ros_name)
        if t is None:
            t = self._topics[ros_name] = Topic(self.dp, dds_topic(ros_name), cls)
        return t

    def subscribe(self, ros_name: str, cls: type, limit_s: float, qos: Qos = QOS_LATEST) -> Stream:
        s = Stream(ros_name, cls, DataReader(self.dp, self._topic(ros_name, cls), qos=qos), float(limit_s))
        self.streams.append(s)
        return s

    def reader(self, ros_name: str, cls: type, qos: Qos = QOS_LATEST) -> DataReader:
        return DataReader(self.dp, self._topic(ros_name, cls), qos=qos)

    def publisher(self, ros_name: str, cls: type, qos: Qos = QOS_LATEST) -> DataWriter:
        w = self.writers[ros_name] = DataWriter(self.dp, self._topic(ros_name, cls), qos=qos)
        return w

    # ---- discovery checks

    def problems(self) -> list[str]:
        """Wrong types and QoS mismatches on our topics, one line each (empty: none).

        A remote writer or reader of one of our topics with another type never matches; it
        is found through DDS's built-in discovery topics and named with its type. A QoS
        mismatch is the requested/offered incompatible-QoS status, named by policy."""
        if self._disc is None:
            self._disc = (BuiltinDataReader(self.dp, BuiltinTopicDcpsPublication),
                          BuiltinDataReader(self.dp, BuiltinTopicDcpsSubscription))
        mine = self.dp.guid
        for kind, rd in zip(("published", "subscribed"), self._disc):
            for smp in rd.take(N=256):  # only what discovery learnt since the last call
                if smp.participant_key == mine or not smp.topic_name.startswith("rt/"):
                    continue
                t = self._topics.get(smp.topic_name[2:])
                if t is None:
                    continue
                tn = t.data_type.__idl_typename__.replace(".", "::")
                if smp.type_name != tn:
                    line = (f"topic {smp.topic_name[2:]} is {kind} elsewhere with type {_ros_type(smp.type_name)}, "
                            f"mdteleop uses {ROS_TYPE.get(t.data_type, _ros_type(tn))}: they never connect")
                    if line not in self._wrong:
                        self._wrong.append(line)
        out = list(self._wrong)
        for s in self.streams:
            st = s.reader.get_requested_incompatible_qos_status()
            if st.total_count:
                out.append(f"topic {s.ros_name}: a publisher's QoS is incompatible with the subscription "
                           f"({_POLICY_NAMES.get(st.last_policy_id, st.last_policy_id)} policy; mdteleop subscribes best "
                           "effort, volatile, keep last 1)")
        for n, w in self.writers.items():
            st = w.get_offered_incompatible_qos_status()
            if st.total_count:
                out.append(f"topic {n}: a subscriber requests QoS that mdteleop does not offer "
                           f"({_POLICY_NAMES.get(st.last_policy_id, st.last_policy_id)} policy; see docs/ros2.md, QoS)")
        return out

    def wait_matched(self, timeout_s: float, streams: list[Stream] | None = None) -> list[Stream]:
        """Wait until every stream (default: all) has a sample, at most ``timeout_s``; the ones without."""
        todo = list(self.streams if streams is None else streams)
        end = time.monotonic() + timeout_s
        while True:
            now = time.monotonic()
            for s in todo:
                if s.last_rx_s < 0 and s.reader.read(1):
                    s.last_rx_s = now
            left = [s for s in todo if s.last_rx_s < 0]
            if not left or now >= end:
                return left
            time.sleep(0.01)

    def close(self) -> None:
        """Drop the participant's entities (Cyclone deletes them with the last reference)."""
        self.streams.clear()
        self.writers.clear()
        self._topics.clear()
        self._disc = None


def _ros_type(dds_name: str) -> str:
    """``pkg::msg::dds_::Type_`` -> ``pkg/msg/Type`` (other names unchanged)."""
    parts = dds_name.split("::")
    if len(parts) == 4 and parts[2] == "dds_" and parts[3].endswith("_"):
        return f"{parts[0]}/{parts[1]}/{parts[3][:-1]}"
    return dds_name
