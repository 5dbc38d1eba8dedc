"""Prometheus text exposition (format 0.0.4), written by hand: counters, gauges and histograms with labels.

Only the event loop thread updates these, so no locks."""

from __future__ import annotations

import bisect
import os
from collections import defaultdict

LATENCY_BUCKETS_S = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)
BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64)


def _labels(names: tuple[str, ...], values: tuple[str, ...], extra: str = "") -> str:
    parts = [f'{n}="{_escape(v)}"' for n, v in zip(names, values)]
    if extra:
        parts.append(extra)
    return "{" + ",".join(parts) + "}" if parts else ""


def _escape(value: str) -> str:
    return str(value).replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')


class Counter:
    kind = "counter"

    def __init__(self, name: str, help: str, labels: tuple[str, ...] = ()) -> None:
        self.name, self.help, self.label_names = name, help, labels
        self.values: dict[tuple[str, ...], float] = defaultdict(float)

    def inc(self, *label_values: str, by: float = 1.0) -> None:
        self.values[tuple(label_values)] += by

    def samples(self) -> list[str]:
        return [f"{self.name}{_labels(self.label_names, k)} {v:g}" for k, v in sorted(self.values.items())]


class Gauge(Counter):
    kind = "gauge"

    def set(self, value: float, *label_values: str) -> None:
        self.values[tuple(label_values)] = value


class Histogram:
    kind = "histogram"

    def __init__(self, name: str, help: str, buckets: tuple[float, ...], labels: tuple[str, ...] = ()) -> None:
        self.name, self.help, self.label_names, self.buckets = name, help, labels, tuple(buckets)
        self.counts: dict[tuple[str, ...], list[int]] = {}
        self.sums: dict[tuple[str, ...], float] = defaultdict(float)

    def observe(self, value: float, *label_values: str) -> None:
        key = tuple(label_values)
        counts = self.counts.setdefault(key, [0] * (len(self.buckets) + 1))
        counts[bisect.bisect_left(self.buckets, value)] += 1  # le semantics: value <= bound
        self.sums[key] += value

    def samples(self) -> list[str]:
        out = []
        for key, counts in sorted(self.counts.items()):
            cumulative = 0
            for bound, c in zip(self.buckets, counts):
                cumulative += c
                le = 'le="%g"' % bound
                out.append(f"{self.name}_bucket{_labels(self.label_names, key, le)} {cumulative}")
            cumulative += counts[-1]
            inf = 'le="+Inf"'
            out.append(f"{self.name}_bucket{_labels(self.label_names, key, inf)} {cumulative}")
            out.append(f"{self.name}_sum{_labels(self.label_names, key)} {self.sums[key]:g}")
            out.append(f"{self.name}_count{_labels(self.label_names, key)} {cumulative}")
        return out


def resident_bytes() -> int:
    """This process's RSS (Linux /proc; 0 elsewhere)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


class Metrics:
    """The server's metrics; `render()` is the body of GET /metrics."""

    def __init__(self) -> None:
        self.requests = Counter("contextflow_requests_total", "Requests received, by op.", ("op",))
        self.errors = Counter("contextflow_errors_total", "Error replies and closes, by error code.", ("code",))
        self.batch_size = Histogram("contextflow_batch_size", "Observations per model call.", BATCH_BUCKETS)
        self.latency = Histogram(
            "contextflow_request_latency_seconds", "Frame received to reply sent, by op.", LATENCY_BUCKETS_S, ("op",)
        )
        self.model_latency = Histogram(
            "contextflow_model_latency_seconds", "Model time per call, by kind.", LATENCY_BUCKETS_S, ("kind",)
        )
        self.model_calls = Counter("contextflow_model_calls_total",
                                   "Infer model calls, by the thread that made them (loop: inline, worker).",
                                   ("thread",))
        self.sessions = Gauge("contextflow_sessions", "Open sessions.")
        self.cache_bytes = Gauge("contextflow_demo_cache_bytes", "Bytes held by cached demo encodings.")
        self.cache_pool_bytes = Gauge("contextflow_demo_cache_pool_bytes",
                                      "Bytes allocated for demo-cache slots (server/demo_pool.py).")
        self.resident_bytes = Gauge("contextflow_process_resident_bytes",
                                    "The server process's resident memory (RSS), read at each scrape.")
        self.cache_entries = Gauge("contextflow_demo_cache_entries", "Cached demo encodings.")
        self.cache_hits = Counter("contextflow_demo_cache_hits_total", "set_demo answered from the cache.")
        self.evictions = Counter("contextflow_demo_cache_evictions_total", "Demo encodings evicted by the budget.")
        # retargeting (server/retargeting.py): each episode's estimate by status, and demos it cannot retarget
        self.retarget = Counter("contextflow_retarget_total", "Episodes localized, by the estimate's status (found, "
                                "uncertain, not_found).", ("status",))
        self.uncalibrated_demos = Counter("contextflow_retarget_uncalibrated_demos_total", "Demos set without a "
                                          "calibration on a retargeting checkpoint (replayed where they were).")
        self.out_of_reach = Counter("contextflow_retarget_out_of_reach_total", "Episodes whose moved path a joint "
                                    "robot's arm cannot reach (IK misses a gripper target by more than REACH_M).")
        # The same counts by transport ("websocket", "grpc"). Separate series, so the unlabelled ones above keep
        # their samples (dashboards and the tests read contextflow_errors_total{code="..."} as it always was).
        self.transport_requests = Counter("contextflow_transport_requests_total", "Requests received, by transport "
                                          "and op.", ("transport", "op"))
        self.transport_errors = Counter("contextflow_transport_errors_total", "Error replies and closes, by transport "
                                        "and error code.", ("transport", "code"))
        self.transport_latency = Histogram("contextflow_transport_request_latency_seconds", "Request received to "
                                           "reply sent, by transport and op.", LATENCY_BUCKETS_S, ("transport", "op"))
        self.transport_sessions = Gauge("contextflow_transport_sessions", "Open sessions, by transport.",
                                        ("transport",))
        # fair share (server/budget.py); transport: websocket, grpc, or http (probes, by the HTTP port's handshakes)
        self.throttled_requests = Counter("contextflow_throttled_requests_total", "Requests held back by a budget "
                                          "(a session's, or the server's for probes and handshakes), by transport.",
                                          ("transport",))
        self.throttled_sessions = Counter("contextflow_throttled_sessions_total", "Sessions that went over their "
                                          "request budget at least once, by transport.", ("transport",))
        self.rate_closed_sessions = Counter("contextflow_rate_closed_sessions_total", "Sessions closed for staying "
                                            "over their request budget (rate_limited), by transport.", ("transport",))
        self.sessions.set(0)
        self.cache_bytes.set(0)
        self.cache_pool_bytes.set(0)
        self.cache_entries.set(0)

    def count_request(self, op: str, transport: str) -> None:
        self.requests.inc(op)
        self.transport_requests.inc(transport, op)

    def count_error(self, code: str, transport: str) -> None:
        self.errors.inc(code)
        self.transport_errors.inc(transport, code)

    def observe_latency(self, seconds: float, op: str, transport: str) -> None:
        self.latency.observe(seconds, op)
        self.transport_latency.observe(seconds, transport, op)

    def render(self) -> str:
        self.resident_bytes.set(resident_bytes())
        lines = []
        for m in vars(self).values():
            lines.append(f"# HELP {m.name} {m.help}")
            lines.append(f"# TYPE {m.name} {m.kind}")
            lines.extend(m.samples())
        return "\n".join(lines) + "\n"
