"""The worker's reply, priced from the packed parser's arrays, carries bit for bit what pricing the
same request's Program objects (language.parse, then CostModel.evaluate_batch) gives."""

import numpy as np
import pytest

from services.simulator.service import price_packed
from shared.contract.language import Program, ProgramError
from shared.contract.messages import FLOAT_DTYPE, SimulationRequest
from shared.robot.pricing import BatchPricer
from shared.robot.tests.test_direct_path import _batch, _parse

PRICER = BatchPricer()


def _reference(assessor_set, tokens, points):
    """The reply's arrays and errors computed from Program objects."""
    outcomes = [_parse(t) for t in tokens]
    rows = [i for i, outcome in enumerate(outcomes) if isinstance(outcome, Program)]
    costs = PRICER.model(assessor_set).evaluate_batch([outcomes[i] for i in rows], trajectory=points > 0, trajectory_points=points or None)
    n = len(tokens)
    cost, risk = np.full(n, np.nan), np.full(n, np.nan)
    assessors, paths = np.zeros((n, len(costs.names))), np.zeros((n, points, 3))
    cost[rows], assessors[rows] = costs.cost, costs.assessors
    risk[rows] = np.where(costs.samples > 1, costs.cost_cvar, np.nan)
    if points:
        paths[rows] = costs.trajectories
    errors = tuple((i, str(outcome)) for i, outcome in enumerate(outcomes) if isinstance(outcome, ProgramError))
    return dict(cost=cost, cost_risk=risk, assessors=assessors, trajectories=paths), errors


@pytest.mark.parametrize("assessor_set, points", [("field", 0), ("user-study", 12)])
def test_the_reply_is_bit_identical_to_pricing_program_objects(assessor_set, points):
    tokens = _batch(23, 400)[:1000]
    fields = price_packed(PRICER, SimulationRequest.pack("r", assessor_set, tokens, trajectory_points=points))
    arrays, errors = _reference(assessor_set, tokens, points)
    assert fields["errors"] == errors and len(errors) >= 200
    assert fields["count"] == len(tokens)
    for name, expected in arrays.items():
        assert fields[name] == expected.astype(FLOAT_DTYPE).tobytes(), name
    assert np.isfinite(np.frombuffer(fields["cost_risk"], dtype=FLOAT_DTYPE)).any()  # FOLLOW rows with their CVaR
