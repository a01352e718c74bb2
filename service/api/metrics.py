"""Prometheus metrics in the text exposition format (0.0.4), written by hand: no client library.

Per worker process: with several uvicorn workers each scrape sees the worker that answered.
Labels are bounded: `route` is the matched route template (`/bodies/{body_id}`), or `unmatched`.
"""

from __future__ import annotations

import threading
from collections import defaultdict

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"
KNOWN_METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"})
BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)


def _escape(value: str) -> str:
    return value.replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')


def _labels(pairs: tuple[tuple[str, str], ...]) -> str:
    return "{" + ",".join(f'{k}="{_escape(v)}"' for k, v in pairs) + "}" if pairs else ""


class Metrics:
    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.requests: dict[tuple, int] = defaultdict(int)  # (method, route, status)
        self.latency: dict[tuple, list] = {}  # (method, route) -> [bucket counts..., sum, count]
        self.bodies: dict[tuple, int] = defaultdict(int)  # (solver, format)
        self.cache: dict[str, int] = defaultdict(int)  # hit / miss
        self.in_flight = 0

    def observe(self, method: str, route: str, status: int, seconds: float) -> None:
        method = method if method in KNOWN_METHODS else "OTHER"  # clients may send any token: bounded labels
        with self._lock:
            self.requests[(method, route, str(status))] += 1
            h = self.latency.setdefault((method, route), [0] * len(BUCKETS) + [0.0, 0])
            for i, b in enumerate(BUCKETS):
                if seconds <= b:
                    h[i] += 1
            h[-2] += seconds
            h[-1] += 1

    def body_generated(self, solver: str, fmt: str, count: int = 1) -> None:
        with self._lock:
            self.bodies[(solver, fmt)] += count

    def cache_lookup(self, hit: bool) -> None:
        with self._lock:
            self.cache["hit" if hit else "miss"] += 1

    def render(self, model_loaded: bool) -> str:
        lines: list[str] = []

        def family(name: str, kind: str, help_: str) -> None:
            lines.append(f"# HELP {name} {help_}")
            lines.append(f"# TYPE {name} {kind}")

        with self._lock:
            family("bodies_http_requests_total", "counter", "HTTP requests answered, by method, route and status.")
            for (m, r, s), n in sorted(self.requests.items()):
                lines.append(f"bodies_http_requests_total{_labels((('method', m), ('route', r), ('status', s)))} {n}")
            family("bodies_http_request_duration_seconds", "histogram", "Time to answer a request, seconds.")
            for (m, r), h in sorted(self.latency.items()):
                base = (("method", m), ("route", r))
                for b, n in zip(BUCKETS, h):
                    lines.append(f"bodies_http_request_duration_seconds_bucket{_labels(base + (('le', repr(b)),))} {n}")
                lines.append(f"bodies_http_request_duration_seconds_bucket{_labels(base + (('le', '+Inf'),))} {h[-1]}")
                lines.append(f"bodies_http_request_duration_seconds_sum{_labels(base)} {h[-2]!r}")
                lines.append(f"bodies_http_request_duration_seconds_count{_labels(base)} {h[-1]}")
            family("bodies_generated_total", "counter", "Bodies solved (cache misses), by solver and output format.")
            for (solver, fmt), n in sorted(self.bodies.items()):
                lines.append(f"bodies_generated_total{_labels((('solver', solver), ('format', fmt)))} {n}")
            family("bodies_cache_lookups_total", "counter", "In-process body cache lookups, by result.")
            for result in ("hit", "miss"):
                lines.append(f"bodies_cache_lookups_total{_labels((('result', result),))} {self.cache[result]}")
            family("bodies_http_requests_in_flight", "gauge", "Requests being answered now.")
            lines.append(f"bodies_http_requests_in_flight {self.in_flight}")
            family("bodies_model_loaded", "gauge", "1 once the body model is loaded in this worker.")
            lines.append(f"bodies_model_loaded {int(model_loaded)}")
        return "\n".join(lines) + "\n"
