"""Pure, sans-I/O lip-sync engine: PCM in, mouth-state frames out.

Nothing in this package imports asyncio, sockets, the environment or metrics
(``tests/core/test_purity.py`` checks it).
"""
