"""Timing shared by the fusion experiments: several callables timed call by call in turn."""

import time


def interleaved_times(fns: dict, calls: int) -> dict:
    """Each callable of ``fns`` (name -> fn) called ``calls`` times, the callables taking turns call by
    call, so that a change in machine speed hits all alike; seconds per call, by name."""
    times = {name: [] for name in fns}
    for _ in range(calls):
        for name, fn in fns.items():
            t = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t)
    return times
