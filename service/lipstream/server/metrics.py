"""Prometheus metrics of the service, on a registry passed in (never the global one in tests).

Labels are low-cardinality by construction: ``role`` ∈ {publish, subscribe}, ``reason`` ∈
the protocol's :class:`~lipstream.core.protocol.ErrorCode` values, ``op`` ∈ {publish,
subscribe, connect}. No session ids, rooms or addresses.

The metrics that change on every audio message or frame (audio seconds, frames sent,
chunk processing time) are :class:`HotCounters`: plain Python numbers that the handlers
add to, read by the registry only when it is scraped. A prometheus_client ``Counter``
or ``Histogram`` takes a lock and looks up its child on every update, which at a few
hundred sessions was a measurable share of the server's own CPU.
"""

from __future__ import annotations

import bisect
from collections.abc import Iterator
from dataclasses import dataclass

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram
from prometheus_client.core import CounterMetricFamily, HistogramMetricFamily, Metric
from prometheus_client.registry import Collector

#: Buckets for the per-chunk processing time (seconds): 50 µs .. 0.5 s, 2.5 ms apart
#: between 10 and 30 ms, where the 20 ms latency target sits.
CHUNK_BUCKETS = (
    5e-5,
    1e-4,
    2.5e-4,
    5e-4,
    1e-3,
    2.5e-3,
    5e-3,
    7.5e-3,
    1e-2,
    1.25e-2,
    1.5e-2,
    1.75e-2,
    2e-2,
    2.25e-2,
    2.5e-2,
    3e-2,
    4e-2,
    5e-2,
    0.1,
    0.5,
)

#: Buckets for the event loop's lateness (seconds): 0.5 ms .. 1 s.
LAG_BUCKETS = (5e-4, 1e-3, 2.5e-3, 5e-3, 1e-2, 2e-2, 5e-2, 0.1, 0.25, 1.0)
#: Buckets for the messages per batched analysis step.
STEP_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256)


class HotCounters(Collector):
    """The per-message metrics as plain numbers; a collector that exports them on scrape.

    Handlers add to the attributes directly (``hot.frames_publish += n``) and call
    :meth:`observe_chunk`; nothing is locked (one event loop owns the object).
    """

    def __init__(self) -> None:
        self.audio_live = 0.0
        self.audio_analyze = 0.0
        self.frames_publish = 0
        self.frames_subscribe = 0
        #: per-bucket (not cumulative) counts of CHUNK_BUCKETS, + one for +Inf
        self.chunk_counts = [0] * (len(CHUNK_BUCKETS) + 1)
        self.chunk_sum = 0.0

    def observe_chunk(self, seconds: float) -> None:
        self.chunk_counts[bisect.bisect_left(CHUNK_BUCKETS, seconds)] += 1
        self.chunk_sum += seconds

    def collect(self) -> Iterator[Metric]:
        audio = CounterMetricFamily(
            "lipstream_audio_seconds",
            "Seconds of audio analysed (live sessions and /v1/analyze)",
            labels=["source"],
        )
        audio.add_metric(["live"], self.audio_live)
        audio.add_metric(["analyze"], self.audio_analyze)
        yield audio
        frames = CounterMetricFamily(
            "lipstream_frames_sent", "Mouth-state messages sent", labels=["role"]
        )
        frames.add_metric(["publish"], self.frames_publish)
        frames.add_metric(["subscribe"], self.frames_subscribe)
        yield frames
        cum, acc = [], 0
        for le, n in zip((*CHUNK_BUCKETS, float("inf")), self.chunk_counts, strict=True):
            acc += n
            cum.append((repr(le) if le != float("inf") else "+Inf", float(acc)))
        yield HistogramMetricFamily(
            "lipstream_chunk_processing_seconds",
            "Wall time to analyse one audio message",
            buckets=cum,
            sum_value=self.chunk_sum,
        )


@dataclass(frozen=True, slots=True)
class Metrics:
    sessions_active: Gauge
    subscribers_active: Gauge
    #: audio seconds, frames sent and chunk processing time
    hot: HotCounters
    protocol_errors: Counter
    dropped_frames: Counter
    broker_errors: Counter
    analyze_requests: Counter
    throttled_seconds: Counter
    analysis_step_sessions: Histogram
    loop_lag_seconds: Histogram

    @classmethod
    def create(cls, registry: CollectorRegistry) -> Metrics:
        hot = HotCounters()
        registry.register(hot)
        return cls(
            sessions_active=Gauge(
                "lipstream_sessions_active", "Publisher sessions open", registry=registry
            ),
            subscribers_active=Gauge(
                "lipstream_subscribers_active", "Subscriber connections open", registry=registry
            ),
            hot=hot,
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
