"""`riskchat bench pricing`: what a batch of candidates costs to price in the decision's own process
(the simulator's pure BatchPricer) and on the simulator workers over the bus, at several sizes,
plain and FOLLOW; the least-squares fit of each is the route the decision takes
(services/decision/data/pricing_route.toml; `python -m services.decision.pricing_bench --write`)."""

from __future__ import annotations

import argparse
import datetime
import json
import os
import statistics
import sys
import time
import uuid
from pathlib import Path
from typing import Sequence

import numpy as np

from services.decision.pricing import FOLLOW, ROUTE_FILE, TRAJECTORY_POINTS, fit_path_cost

PLAIN_SIZES = (1, 4, 16, 64, 256)
FOLLOW_SIZES = (1, 4, 16)


def _programs(count: int, follow: bool, seed: int) -> list[tuple[str, ...]]:
    """Random consistent programs of 4 to 8 commands (a 14-token program has about 7): with a
    FOLLOW in each, or none."""
    from shared.contract.language import load_language
    from shared.robot.kinematics.model import random_programs

    rng = np.random.default_rng(seed)
    found: list[tuple[str, ...]] = []
    while len(found) < count:
        for program in random_programs(load_language(), 4 * count, rng, min_commands=4, max_commands=8, allow_follow=follow):
            if (FOLLOW in program.tokens) == follow and len(found) < count:
                found.append(tuple(program.tokens))
    return found


def _median_ms(fn, repeats: int) -> float:
    fn()  # warm
    timings = []
    for _ in range(repeats):
        started = time.perf_counter()
        fn()
        timings.append(time.perf_counter() - started)
    return statistics.median(timings) * 1000.0


def _batches(seed: int) -> list[tuple[int, int, list[tuple[str, ...]]]]:
    plain, follow = _programs(max(PLAIN_SIZES), False, seed), _programs(max(FOLLOW_SIZES), True, seed + 1)
    return [(n, 0, plain[:n]) for n in PLAIN_SIZES] + [(0, n, follow[:n]) for n in FOLLOW_SIZES]


def run_bench(repeats: int = 15, workers: int = 2, seed: int = 11) -> dict:
    """Both paths on the same batches in one run; the fitted route and the measurements."""
    from riskchat.stack.processes import Stack, free_loopback_port
    from services.decision.engine import DecisionSettings
    from services.decision.workers import WorkerPool
    from shared.robot.pricing import BatchPricer
    from shared.runtime.bus import Bus
    from shared.runtime.profiles import load_profile

    assessor_set = DecisionSettings.load().assessor_set
    batches = _batches(seed)
    pricer = BatchPricer()
    in_process = [(p, f, _median_ms(lambda b=batch: pricer.price(assessor_set, b, TRAJECTORY_POINTS), repeats)) for p, f, batch in batches]
    print(f"  in process: {[(p, f, round(ms, 3)) for p, f, ms in in_process]}", file=sys.stderr)
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    profile = load_profile("local")
    bus = Bus.open(profile, robot_id=f"bench-{uuid.uuid4().hex[:6]}", connect=[], listen=[endpoint])
    stack = Stack(profile, bus.keys.robot, [endpoint])
    try:
        pool = WorkerPool(bus)
        for _ in range(workers):
            stack.start("simulator")
        if not pool.wait_for(workers, 30.0):
            raise RuntimeError(f"only {len(pool.alive())} simulator workers came up")
        over_bus = [(p, f, _median_ms(lambda b=batch: pool.price(b, assessor_set, 10.0, TRAJECTORY_POINTS), repeats)) for p, f, batch in batches]
    finally:
        stack.stop()
        bus.close()
    print(f"  over the bus ({workers} workers): {[(p, f, round(ms, 3)) for p, f, ms in over_bus]}", file=sys.stderr)
    route = {"in_process": fit_path_cost(in_process).model_dump(), "workers": fit_path_cost(over_bus).model_dump()}
    rows = [{"plain": p, "follow": f, "in_process_ms": round(a, 3), "workers_ms": round(b, 3), "workers_over_in_process": round(b / a, 3)}
            for (p, f, a), (_, _, b) in zip(in_process, over_bus)]
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return {"assessor_set": assessor_set, "workers": workers, "repeats": repeats, "trajectory_points": TRAJECTORY_POINTS,
            "batches": rows, "route": route, "load_1min": round(load, 2)}


def route_file_text(result: dict) -> str:
    """The data file the decision reads, with the measurement it came from."""
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    lines = [
        "# Where the decision prices a batch: in its own process (the simulator's BatchPricer) or on the",
        "# simulator workers over the bus, whichever these fits predict is faster (pricing.PricingRoute).",
        "# Written by `python -m services.decision.pricing_bench --write` from the medians below (ms).",
        f"# batches (plain, follow, in process ms, workers ms): {[(r['plain'], r['follow'], r['in_process_ms'], r['workers_ms']) for r in result['batches']]}",
        "[route]",
        f'measured = "{stamp}, {result["workers"]} workers, {result["repeats"]} repeats, assessor set {result["assessor_set"]}, 1-min load {result["load_1min"]} on {os.cpu_count()} cores"',
    ]
    for path in ("in_process", "workers"):
        cost = result["route"][path]
        lines += [f"[route.{path}]", f"fixed_ms = {cost['fixed_ms']}", f"per_program_ms = {cost['per_program_ms']}", f"per_follow_ms = {cost['per_follow_ms']}"]
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--write", action="store_true", help=f"write the fitted route to {ROUTE_FILE}")
    args = parser.parse_args(argv)
    result = run_bench(args.repeats)
    if args.write:
        Path(ROUTE_FILE).write_text(route_file_text(result))
        print(f"wrote {ROUTE_FILE}", file=sys.stderr)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
