"""`python tests/count_model_entries.py RECORD ARGS...`: contextflow-serve ARGS, with the model's entry points
counted (tests/test_server_inline.py). Every call into ContextFlowPolicy.encode_demo / sample_actions, on whichever
thread, adds one to a counter of callers inside the model for its duration; after each call RECORD (json) holds the
calls so far, the most that were ever inside at once, and the calls per thread (by name). The served code is not
changed: the real methods run, wrapped."""

from __future__ import annotations

import functools
import json
import os
import sys
import threading


def instrument(record: str) -> None:
    from contextflow.model.policy import ContextFlowPolicy

    lock = threading.Lock()
    state = {"inside": 0, "most": 0, "calls": 0, "threads": {}}

    def counted(method):
        @functools.wraps(method)
        def wrapper(*args, **kwargs):
            with lock:
                state["inside"] += 1
                state["most"] = max(state["most"], state["inside"])
                state["calls"] += 1
                name = threading.current_thread().name
                state["threads"][name] = state["threads"].get(name, 0) + 1
            try:
                return method(*args, **kwargs)
            finally:
                with lock:
                    state["inside"] -= 1
                    tmp = f"{record}.tmp"
                    with open(tmp, "w") as f:
                        json.dump({k: v for k, v in state.items() if k != "inside"}, f)
                    os.replace(tmp, record)
        return wrapper

    for name in ("encode_demo", "sample_actions"):
        setattr(ContextFlowPolicy, name, counted(getattr(ContextFlowPolicy, name)))


if __name__ == "__main__":
    instrument(sys.argv[1])
    from contextflow.server.cli import main

    sys.exit(main(sys.argv[2:]))
