"""Simulator worker: a Zenoh queryable that prices a batch of candidate programs."""

from __future__ import annotations

import gc
import time
from typing import Sequence

import numpy as np

from shared.robot.pricing import BatchPricer, UnknownAssessorSet
from shared.contract.language import ProgramError
from shared.contract.messages import FLOAT_DTYPE, SimulationRequest, SimulationResult, vocabulary_hash
from shared.runtime.service import InputError, ServiceRuntime, run_service


class SimulatorWorker:
    """Answers each SimulationRequest on this worker's key with the batch's assessments as arrays."""

    def __init__(self, runtime: ServiceRuntime, pricer: BatchPricer):
        self.runtime = runtime
        self.pricer = pricer
        self.language_hash = vocabulary_hash(pricer.language.vocabulary)

    def on_request(self, request: SimulationRequest) -> SimulationResult:
        if request.language_hash != self.language_hash:
            raise InputError(f"request {request.request_id} uses language {request.language_hash[:12]}, this worker speaks "
                             f"{self.language_hash[:12]}: run both from the same language.toml")
        try:
            return answer(self.pricer, request, self.runtime.instance)
        except UnknownAssessorSet as exc:
            raise InputError(str(exc)) from None


def answer(pricer: BatchPricer, request: SimulationRequest, worker_id: str) -> SimulationResult:
    """The result of a (decoded, hence bounded) request; UnknownAssessorSet for a set no file describes."""
    started = time.perf_counter()
    fields = price_packed(pricer, request)
    return SimulationResult(request_id=request.request_id, worker_id=worker_id, assessor_set=request.assessor_set,
                            elapsed_s=time.perf_counter() - started, **fields)


def price_packed(pricer: BatchPricer, request: SimulationRequest) -> dict:
    """SimulationResult's array fields for a request: NaN cost and the error for inconsistent programs.
    The rows the packed parser accepts are priced from its arrays, without Program objects."""
    model = pricer.model(request.assessor_set)
    ids, offsets = request.arrays()
    packed = pricer.parser.parse_arrays(ids, offsets)  # the tokens of a rejected row only are built
    trajectory_points = request.trajectory_points
    n = packed.count
    errors = [(index, str(outcome)) for index, outcome in packed.slow.items() if isinstance(outcome, ProgramError)]
    names = model.assessor_names
    assessors = np.full((n, len(names)), np.nan)
    cost = np.full(n, np.nan)
    risk = np.full(n, np.nan)
    paths = np.zeros((n, trajectory_points, 3))
    rows, batch = pricer.evaluate_packed(request.assessor_set, packed, trajectory_points)
    if rows:
        assessors[rows] = batch.assessors
        cost[rows] = batch.cost
        risk[rows] = np.where(batch.samples > 1, batch.cost_cvar, np.nan)
        if batch.trajectories is not None:
            paths[rows] = batch.trajectories
    broken = ~(np.isfinite(cost) & np.isfinite(assessors).all(axis=1))
    broken[[index for index, _ in errors]] = False
    errors += [(int(index), "the cost model gave a non-finite value") for index in np.flatnonzero(broken)]
    cost[broken] = np.nan  # nothing non-finite is sent but NaN, which says "not simulated"
    assessors[~np.isfinite(cost)] = 0.0
    risk[~np.isfinite(risk)] = np.nan
    paths[~np.isfinite(paths)] = 0.0
    return dict(count=n, assessor_names=tuple(names), assessors=assessors.astype(FLOAT_DTYPE).tobytes(), cost=cost.astype(FLOAT_DTYPE).tobytes(),
                cost_risk=risk.astype(FLOAT_DTYPE).tobytes(), risk_measure=f"CVaR{model.cvar_level:g}", trajectory_points=trajectory_points,
                trajectories=paths.astype(FLOAT_DTYPE).tobytes(), errors=tuple(sorted(errors)))


def build(runtime: ServiceRuntime) -> None:
    pricer = BatchPricer()
    pricer.instruction_table("user-study")  # fail at start, not at the first query, on a bad data file
    worker = SimulatorWorker(runtime, pricer)
    runtime.on_query(runtime.keys.sim_worker(runtime.instance), SimulationRequest, worker.on_request)
    gc.freeze()  # what start-up built (model, tables, modules) is never garbage: kept out of every later collection


def main(argv: Sequence[str] | None = None) -> int:
    return run_service("simulator", "Simulator worker: prices candidate programs (a Zenoh queryable).", build, argv)
