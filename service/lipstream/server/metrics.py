"""Prometheus metrics of the service, on a registry passed in (never the global one in tests).

Labels are low-cardinality by construction: ``role`` ∈ {publish, subscribe}, ``reason`` ∈
the protocol's :class:`~lipstream.core.protocol.ErrorCode` values, ``op`` ∈ {publish,
subscribe, connect}. No session ids, rooms or addresses.
"""

from __future__ import annotations

from dataclasses import dataclass

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

#: Buckets for the per-chunk processing time (seconds): 50 µs .. 0.5 s.
CHUNK_BUCKETS = (5e-5, 1e-4, 2.5e-4, 5e-4, 1e-3, 2.5e-3, 5e-3, 1e-2, 2.5e-2, 5e-2, 0.1, 0.5)

#: Buckets for the event loop's lateness (seconds): 0.5 ms .. 1 s.
LAG_BUCKETS = (5e-4, 1e-3, 2.5e-3, 5e-3, 1e-2, 2e-2, 5e-2, 0.1, 0.25, 1.0)
#: Buckets for the messages per batched analysis step.
STEP_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256)


@dataclass(frozen=True, slots=True)
class Metrics:
    sessions_active: Gauge
    subscribers_active: Gauge
    audio_seconds: Counter
    frames_sent: Counter
    chunk_seconds: Histogram
    protocol_errors: Counter
    dropped_frames: Counter
    broker_errors: Counter
    analyze_requests: Counter
    throttled_seconds: Counter
    analysis_step_sessions: Histogram
    loop_lag_seconds: Histogram

    @classmethod
    def create(cls, registry: CollectorRegistry) -> Metrics:
        return cls(
            sessions_active=Gauge(
                "lipstream_sessions_active", "Publisher sessions open", registry=registry
            ),
            subscribers_active=Gauge(
                "lipstream_subscribers_active", "Subscriber connections open", registry=registry
            ),
            audio_seconds=Counter(
                "lipstream_audio_seconds",
                "Seconds of audio analysed (live sessions and /v1/analyze)",
                ["source"],
                registry=registry,
            ),
            frames_sent=Counter(
                "lipstream_frames_sent",
                "Mouth-state messages sent",
                ["role"],
                registry=registry,
            ),
            chunk_seconds=Histogram(
                "lipstream_chunk_processing_seconds",
                "Wall time to analyse one audio message",
                buckets=CHUNK_BUCKETS,
                registry=registry,
            ),
            protocol_errors=Counter(
                "lipstream_protocol_errors",
                "Connections closed with a protocol error, by error code",
                ["reason"],
                registry=registry,
            ),
            dropped_frames=Counter(
                "lipstream_dropped_frames",
                "Mouth-state messages dropped from full subscriber queues",
                registry=registry,
            ),
            broker_errors=Counter(
                "lipstream_broker_errors",
                "Broker failures (publish, subscribe, connect)",
                ["op"],
                registry=registry,
            ),
            analyze_requests=Counter(
                "lipstream_analyze_requests",
                "POST /v1/analyze requests by HTTP status",
                ["status"],
                registry=registry,
            ),
            throttled_seconds=Counter(
                "lipstream_throttled_seconds",
                "Wall time publishers were held back for sending faster than real time",
                registry=registry,
            ),
            loop_lag_seconds=Histogram(
                "lipstream_event_loop_lag_seconds",
                "How late the event loop woke a 100 ms timer: time every connection waited "
                "for the loop",
                buckets=LAG_BUCKETS,
                registry=registry,
            ),
            analysis_step_sessions=Histogram(
                "lipstream_analysis_step_sessions",
                "Audio messages analysed together in one batched analysis step",
                buckets=STEP_BUCKETS,
                registry=registry,
            ),
        )
