"""Prometheus metrics of one gateway (served at ``/metrics``).

One registry per app (not the process-global default) so that tests, and a process that
builds several apps, count apart. No label carries a node id or a pose: labels multiply
series, and a fleet of nodes would make the scrape grow with the fleet; per-node figures are
in ``GET /api/v1/nodes/{id}``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

#: frame arrival -> pose sent on the push socket (s); the engine's revolution wait included
LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.2, 0.3, 0.5, 1.0, 2.0, 5.0)


@dataclass
class Metrics:
    registry: CollectorRegistry = field(default_factory=CollectorRegistry)

    def __post_init__(self) -> None:
        r = self.registry
        self.frames = Counter("lidar_ips_frames", "Node DATA frames delivered", registry=r)
        self.frame_bytes = Counter("lidar_ips_frame_bytes", "Bytes of node messages", registry=r)
        self.packets = Counter("lidar_ips_packets", "X2 packets decoded", registry=r)
        self.checksum_errors = Counter(
            "lidar_ips_checksum_errors", "X2 packets rejected by checksum", registry=r
        )
        self.bad_frames = Counter(
            "lidar_ips_bad_frames", "Node messages rejected", ["kind"], registry=r
        )
        self.duplicate_frames = Counter(
            "lidar_ips_duplicate_frames", "Resent frames already delivered", registry=r
        )
        self.lost_frames = Counter(
            "lidar_ips_lost_frames", "Frames a node dropped from its ring (gaps)", registry=r
        )
        self.dropped_bytes = Counter(
            "lidar_ips_engine_dropped_bytes",
            "X2 bytes dropped because an engine fell behind",
            registry=r,
        )
        self.poses = Counter("lidar_ips_poses", "Poses published", ["quality"], registry=r)
        self.engine_failures = Counter(
            "lidar_ips_engine_failures", "Engine jobs that raised (engine restarted)", registry=r
        )
        self.latency = Histogram(
            "lidar_ips_frame_to_push_seconds",
            "Arrival of the frame completing a revolution to its pose leaving for subscribers",
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.nodes_connected = Gauge(
            "lidar_ips_nodes_connected", "Nodes with an open stream", registry=r
        )
        self.engine_queue_bytes = Gauge(
            "lidar_ips_engine_queue_bytes", "X2 bytes waiting for an engine worker", registry=r
        )
        self.writer_queue_poses = Gauge(
            "lidar_ips_writer_queue_poses", "Poses waiting to be written", registry=r
        )
        self.writer_queue_measurements = Gauge(
            "lidar_ips_writer_queue_measurements",
            "Range measurements waiting to be written",
            registry=r,
        )
        self.push_subscribers = Gauge(
            "lidar_ips_push_subscribers", "Open live-push sockets", registry=r
        )
