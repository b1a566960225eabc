"""The WebSocket service: the only code that imports asyncio, websockets, prometheus_client, redis.

It moves bytes between sockets and :mod:`lipstream.core`; it keeps no DSP state itself.

* :mod:`.app`       — the server: connection handlers, session admission, shutdown
* :mod:`.http`      — plain HTTP routes on the same port (health, metrics, /v1/analyze, static)
* :mod:`.rooms`     — rooms and bounded per-subscriber queues (oldest dropped first)
* :mod:`.broker`    — in-memory and Redis pub/sub fan-out between workers and machines
* :mod:`.auth`      — HS256 tokens and the Origin allow-list
* :mod:`.metrics`   — Prometheus metrics on a registry passed in
* :mod:`.process`   — one server process: its event loop, the warm-up, the app, signals
* :mod:`.workers`   — ``--workers N`` processes sharing the port (SO_REUSEPORT)
* :mod:`.commands`  — the ``serve``, ``stream``, ``subscribe``, ``healthcheck`` commands
"""
