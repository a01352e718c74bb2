"""A stand-in uvicorn worker for the readiness test: a spawned child of the test process that
marks itself ready and answers `Siblings.loading()` when told (multiprocessing needs it importable)."""

from __future__ import annotations

from pathlib import Path

from service.api.readiness import Siblings


def worker(folder: str, workers: int, orders, answers) -> None:
    siblings = Siblings(Path(folder), workers)
    for order in iter(orders.get, "stop"):
        if order == "mark":
            siblings.mark_ready()
            answers.put("marked")
        else:
            answers.put(siblings.loading())
