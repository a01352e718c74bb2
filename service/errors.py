"""The domain's one verdict on bad input, shared by every layer.

`InputRejected` marks an error caused by what a client sent (a malformed BVH file, a skeleton
that is not a biped, an out-of-range measurement, an empty time range). The API answers those
with a 4xx problem; any other exception is the service's own fault (a 500, logged with its
traceback). It subclasses `ValueError` so callers that only know Python's convention still work.
"""

from __future__ import annotations


class InputRejected(ValueError):
    """The input cannot be processed as given; the message says why, in the client's terms."""


__all__ = ["InputRejected"]
