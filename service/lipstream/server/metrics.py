"""Prometheus metrics of the service, on a registry passed in (never the global one in tests).

Labels are low-cardinality by construction: ``role`` ∈ {publish, subscribe}, ``reason`` ∈
the protocol's :class:`~lipstream.core.protocol.ErrorCode` values, ``op`` ∈ {publish,
subscribe, connect}. No session ids, rooms or addresses.

The metrics that change on every audio message or frame (audio seconds, frames sent,
chunk processing time) are :class:`FastCounter` / :class:`FastHistogram`: plain Python
numbers that the handlers add to, read by the registry only when it is scraped. A
prometheus_client ``Counter`` or ``Histogram`` takes a lock and looks up its child on
every update, which at a few hundred sessions was a measurable share of the server's
own CPU.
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


class FastCounter(Collector):
    """A counter with one label, as plain numbers: ``c.values[label_value] += x``.

    Exported as ``<name>_total`` when the registry is scraped. Nothing is locked: one
    event loop owns it (a prometheus_client ``Counter`` locks, and looks its child up by
    label, on every ``inc``).
    """

    def __init__(self, name: str, documentation: str, label: str, values: tuple[str, ...]):
        self.name, self.documentation = name, documentation
        #: label names, as prometheus_client's metrics keep them
        self._labelnames = (label,)
        self.values = dict.fromkeys(values, 0.0)

    def _family(self) -> CounterMetricFamily:
        return CounterMetricFamily(self.name, self.documentation, labels=self._labelnames)

    def describe(self) -> list[Metric]:
        return [self._family()]

    def collect(self) -> Iterator[Metric]:
        family = self._family()
        for value, n in self.values.items():
            family.add_metric([value], n)
        yield family


class FastHistogram(Collector):
    """A histogram without labels, as plain numbers: ``h.observe(x)`` (a bisect and two
    adds), exported when the registry is scraped."""

    def __init__(self, name: str, documentation: str, buckets: tuple[float, ...]):
        self.name, self.documentation = name, documentation
        self._labelnames: tuple[str, ...] = ()
        self.buckets = buckets
        #: per-bucket (not cumulative) counts of ``buckets``, and one for +Inf
        self.counts = [0] * (len(buckets) + 1)
        self.sum = 0.0

    def observe(self, value: float) -> None:
        self.counts[bisect.bisect_left(self.buckets, value)] += 1
        self.sum += value

    def _family(self, buckets: list[tuple[str, float]] | None = None) -> HistogramMetricFamily:
        return HistogramMetricFamily(
            self.name,
            self.documentation,
            buckets=buckets,
            sum_value=self.sum if buckets is not None else None,
        )

    def describe(self) -> list[Metric]:
        return [self._family()]

    def collect(self) -> Iterator[Metric]:
        cum, acc = [], 0
        for le, n in zip((*self.buckets, float("inf")), self.counts, strict=True):
            acc += n
            cum.append(("+Inf" if le == float("inf") else repr(le), float(acc)))
        yield self._family(cum)


@dataclass(frozen=True, slots=True)
class Metrics:
    sessions_active: Gauge
    subscribers_active: Gauge
    audio_seconds: FastCounter
    frames_sent: FastCounter
    chunk_seconds: FastHistogram
    protocol_errors: Counter
    dropped_frames: Counter
    broker_errors: Counter
    analyze_requests: Counter
    throttled_seconds: Counter
    analysis_step_sessions: Histogram
    loop_lag_seconds: Histogram
    #: WHIP (WebRTC) publisher sessions open; they are in sessions_active as well
    webrtc_sessions_active: Gauge
    #: POST /v1/whip answers by HTTP status
    whip_requests: Counter
    #: WHIP sessions ended, by how (``end``: DELETE, ``idle``, ``disconnect``, ...)
    webrtc_sessions_ended: Counter
    #: seconds of WHIP audio dropped because a session fell behind (server overloaded)
    webrtc_dropped_seconds: Counter

    @classmethod
    def create(cls, registry: CollectorRegistry) -> Metrics:
        # The three that change on every audio message or frame (see the module).
        audio = FastCounter(
            "lipstream_audio_seconds",
            "Seconds of audio analysed (live WebSocket sessions, /v1/analyze, WHIP sessions)",
            "source",
            ("live", "analyze", "webrtc"),
        )
        frames = FastCounter(
            "lipstream_frames_sent", "Mouth-state messages sent", "role", ("publish", "subscribe")
        )
        chunk = FastHistogram(
            "lipstream_chunk_processing_seconds",
            "Wall time to analyse one audio message",
            CHUNK_BUCKETS,
        )
        for c in (audio, frames, chunk):
            registry.register(c)
        return cls(
            sessions_active=Gauge(
                "lipstream_sessions_active", "Publisher sessions open", registry=registry
            ),
            subscribers_active=Gauge(
                "lipstream_subscribers_active", "Subscriber connections open", registry=registry
            ),
            audio_seconds=audio,
            frames_sent=frames,
            chunk_seconds=chunk,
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
            webrtc_sessions_active=Gauge(
                "lipstream_webrtc_sessions_active",
                "WHIP (WebRTC) publisher sessions open (counted in lipstream_sessions_active too)",
                registry=registry,
            ),
            whip_requests=Counter(
                "lipstream_whip_requests",
                "POST /v1/whip offers by HTTP status of the answer",
                ["status"],
                registry=registry,
            ),
            webrtc_sessions_ended=Counter(
                "lipstream_webrtc_sessions_ended",
                "WHIP sessions ended, by reason (end, shutdown, disconnect, error)",
                ["reason"],
                registry=registry,
            ),
            webrtc_dropped_seconds=Counter(
                "lipstream_webrtc_dropped_seconds",
                "Seconds of WHIP audio dropped because its session fell over 2 s behind",
                registry=registry,
            ),
            analysis_step_sessions=Histogram(
                "lipstream_analysis_step_sessions",
                "Audio messages analysed together in one batched analysis step",
                buckets=STEP_BUCKETS,
                registry=registry,
            ),
        )
