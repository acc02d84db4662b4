"""Throughput of the in-process cost model: candidate programs priced per second.

    python -m services.simulator.bench            # JSON on stdout
    python -m services.simulator.bench --sizes 100 1000 --repeats 3

Programs are random consistent programs of `commands` commands (seeded), priced with one CostModel
(the `field` set unless told) through CostModel.evaluate_batch, the array path a worker uses; the
figure is the median over repeats, each repeat pricing at least `min_programs` programs in batches
of the given size.  FOLLOW is benchmarked apart because every FOLLOW program is simulated once per
target track.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from typing import Sequence

import numpy as np

from shared.robot.assessors import CostModel
from shared.robot.kinematics.model import FollowTracks, random_programs
from shared.contract.language import Program


def _rates(price, programs: Sequence[Program], size: int, repeats: int, min_programs: int) -> tuple[float, float]:
    """Median programs per wall-clock second and per CPU second of this process, over repeats; each
    repeat prices >= min_programs in batches of `size`. On a shared machine the wall-clock figure
    drops with the load; the CPU figure is what one worker does with a core to itself (cache and
    memory-bandwidth contention still lower it)."""
    batches = [programs[i : i + size] for i in range(0, len(programs), size)]
    per_repeat = max(1, -(-min_programs // size))
    price(batches[0])  # warm-up: first-touch allocations, caches
    wall, cpu = [], []
    for _ in range(repeats):
        started, started_cpu = time.perf_counter(), time.process_time()
        priced = 0
        for b in range(per_repeat):
            batch = batches[b % len(batches)]
            price(batch)
            priced += len(batch)
        wall.append(priced / (time.perf_counter() - started))
        cpu.append(priced / max(time.process_time() - started_cpu, 1e-9))
    return statistics.median(wall), statistics.median(cpu)


def _rate(price, programs: Sequence[Program], size: int, repeats: int, min_programs: int) -> float:
    return _rates(price, programs, size, repeats, min_programs)[0]


def _with_follow(model: CostModel, count: int, commands: int, rng: np.random.Generator) -> list[Program]:
    """Random programs of `commands` commands that each contain one TUNETRACKER and one FOLLOW."""
    language = model.language
    programs = []
    for base in random_programs(language, count, rng, commands - 2, commands - 2, allow_follow=False):
        tokens = list(base.tokens[:-1])
        tokens += ["TUNETRACKER", "FOLLOW", str(rng.choice(list(language.numbers))), language.execute]
        programs.append(language.parse(tokens))
    return programs


def _median_ms(fn, repeats: int) -> float:
    fn()  # warm-up
    timings = []
    for _ in range(repeats):
        started = time.perf_counter()
        fn()
        timings.append(time.perf_counter() - started)
    return round(statistics.median(timings) * 1000, 3)


def wire_path_ms(assessor_set: str, programs: Sequence[Program], repeats: int) -> dict:
    """Median ms of each stage of a worker's answer to one packed request of `programs`, without
    Zenoh: what the bus figures of `riskchat bench simulator` are made of."""
    from services.simulator.service import answer
    from shared.contract.codec import decode, encode
    from shared.contract.messages import SimulationRequest, SimulationResult
    from shared.robot.pricing import BatchPricer

    pricer = BatchPricer()
    parser = pricer.parser
    model = pricer.model(assessor_set)
    table = pricer.instruction_table(assessor_set)
    tokens = [p.tokens for p in programs]
    payload = encode(SimulationRequest.pack("bench", assessor_set, tokens, trajectory_points=0))
    request = decode(payload, SimulationRequest)
    reply = encode(answer(pricer, request, "bench"))
    ids, offsets = request.arrays()
    packed = parser.parse_arrays(ids, offsets)
    encoded = table.encode(packed.instruction_index, packed.command_counts)
    return {
        "programs": len(programs),
        "caller_packs_request": _median_ms(lambda: encode(SimulationRequest.pack("bench", assessor_set, tokens, trajectory_points=0)), repeats),
        "worker_whole_path": _median_ms(lambda: encode(answer(pricer, decode(payload, SimulationRequest), "bench")), repeats),
        "worker_packed_parse": _median_ms(lambda: parser.parse_arrays(ids, offsets), repeats),
        "worker_encode_from_parse": _median_ms(lambda: table.encode(packed.instruction_index, packed.command_counts), repeats),
        "worker_cost_model": _median_ms(lambda: model.evaluate_encoded(encoded), repeats),
        "packed_parse_to_programs": _median_ms(lambda: parser.parse(ids, offsets, request.programs()), repeats),
        "language_parse_of_the_same": _median_ms(lambda: [pricer.language.parse(t) for t in tokens], repeats),
        "cost_model": _median_ms(lambda: model.evaluate_batch(list(programs)), repeats),
        "caller_unpacks_result": _median_ms(lambda: decode(reply, SimulationResult).assessments(), repeats),
        "note": "worker_*: the stages of worker_whole_path (parse to arrays, instruction ids from them, pricing); "
                "packed_parse_to_programs and cost_model (Simulator.encode of Program objects + pricing): the path through Programs",
    }


def _follow_rates(model: CostModel, fast, follow_programs: int, commands: int, repeats: int, rng: np.random.Generator) -> dict:
    """FOLLOW programs priced apart, and the one-off cost of the model's track table."""
    language = model.language
    followed = _with_follow(model, follow_programs, commands, rng)
    started = time.perf_counter()
    FollowTracks(model.profile, language.seconds_per_unit * max(language.numbers.values()))
    table_seconds = time.perf_counter() - started
    follow_rate, follow_cpu_rate = _rates(fast, followed, len(followed), repeats, follow_programs * 2)
    return {
        "programs_per_second": round(follow_rate),
        "programs_per_cpu_second": round(follow_cpu_rate),
        "samples_per_program": model.profile.follow_samples,
        "simulated_tracks_per_second": round(follow_rate * model.profile.follow_samples),
        "track_table_build_s": round(table_seconds, 4),
        "note": "each FOLLOW program is simulated once per target track; the track table is built once per model",
    }


def run_bench(
    sizes: Sequence[int] = (100, 1000, 10000),
    assessor_set: str = "field",
    commands: int = 12,
    repeats: int = 5,
    min_programs: int = 20000,
    follow_programs: int = 200,
    seed: int = 12,
) -> dict:
    """Measure programs per second at each batch size (no FOLLOW), and FOLLOW's cost apart."""
    model = CostModel.from_config(assessor_set)
    language = model.language
    rng = np.random.default_rng(seed)
    largest = max(sizes)
    programs = random_programs(language, largest, rng, commands, commands, allow_follow=False)

    def fast(batch):
        return model.evaluate_batch(batch)

    def objects(batch):
        return model.evaluate(batch, trajectory=False)

    def with_trajectory(batch):
        return model.evaluate(batch, trajectory=True)

    result: dict = {
        "assessor_set": assessor_set,
        "commands_per_program": commands,
        "repeats": repeats,
        "statistic": "median over repeats",
    }
    measured = {size: _rates(fast, programs[:size], size, repeats, min_programs) for size in sizes}
    result["programs_per_second"] = {str(size): round(wall) for size, (wall, _) in measured.items()}
    result["programs_per_cpu_second"] = {str(size): round(cpu) for size, (_, cpu) in measured.items()}
    mid = min(1000, largest)
    result["programs_per_second_as_objects"] = {str(mid): round(_rate(objects, programs[:mid], mid, repeats, min_programs // 4))}
    result["programs_per_second_with_trajectory"] = {str(mid): round(_rate(with_trajectory, programs[:mid], mid, repeats, min_programs // 10))}

    started = time.perf_counter()
    tokens = [p.tokens for p in programs[:mid]]
    for t in tokens:
        language.parse(t)
    result["parse_programs_per_second"] = round(len(tokens) / (time.perf_counter() - started))
    result["wire_path_ms"] = wire_path_ms(assessor_set, programs[:mid], max(repeats, 9))

    result["follow"] = _follow_rates(model, fast, follow_programs, commands, repeats, rng)
    result["machine"] = {"python": platform.python_version(), "numpy": np.__version__, "cpus": os.cpu_count(), "processor": platform.processor() or platform.machine(),
                         "load_average_1min": round(os.getloadavg()[0], 2)}
    return result


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[100, 1000, 10000])
    parser.add_argument("--assessors", default="field")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    print(json.dumps(run_bench(args.sizes, args.assessors, repeats=args.repeats), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
